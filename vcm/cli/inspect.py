"""``vcm info`` and ``vcm convert``: look at inputs and change their format."""

from __future__ import annotations

import json

import click

from vcm.cli._common import CONTEXT, is_latent_file, read_inputs, user_errors


@click.command(context_settings=CONTEXT)
@click.argument("paths", nargs=-1, required=True)
@click.option("--topology", "-t", metavar="FILE", help="Mesh file with the cells, for PC2/MDD input.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of text.")
@user_errors
def info(paths: tuple[str, ...], topology: str | None, as_json: bool) -> None:
    """Describe a mesh sequence, a .vcm stream, a .vcmm model bundle or a latent file.

    For a sequence: frames, vertices, cells and their kind, connected components, boundary
    and non-manifold edges, bounding box and the topology hash (equal hashes mean identical
    connectivity, whatever the positions).

    \b
    Examples:
      vcm info seq/*.obj
      vcm info cache.pc2 --topology rest.obj --json
      vcm info shot.vcm
      vcm info model.vcmm
    """
    if len(paths) == 1 and paths[0].endswith(".vcm"):
        from vcm.codec import open_stream

        data = open_stream(paths[0]).info()
    elif len(paths) == 1 and paths[0].endswith(".vcmm"):
        from vcm.models.pca_bundle import load_model

        data = load_model(paths[0]).info()
    elif len(paths) == 1 and paths[0].endswith(".npz") and is_latent_file(paths[0]):
        from vcm.formats.latent_file import read_latents

        data = read_latents(paths[0]).info()
    else:
        seq = read_inputs(paths, topology)
        topo = seq.topology
        lo, hi = seq.bbox()
        data = {
            "source": seq.name,
            "frames": seq.n_frames,
            "vertices": seq.n_vertices,
            "cells": topo.n_cells,
            "cell_kind": topo.kind.value,
            **topo.stats(),
            "bbox_min": [round(float(x), 6) for x in lo],
            "bbox_max": [round(float(x), 6) for x in hi],
            "bbox_diagonal": round(float(((hi - lo) ** 2).sum() ** 0.5), 6),
            "frame_rate": seq.frame_rate,
            "attributes": sorted(seq.attributes),
            "topology_hash": topo.hash(),
        }
    if as_json:
        click.echo(json.dumps(data, indent=None))
        return
    width = max(len(k) for k in data)
    for key, value in data.items():
        if isinstance(value, float):
            value = f"{value:.6g}"
        elif isinstance(value, list) and value and isinstance(value[0], float):
            value = " ".join(f"{v:.6g}" for v in value)
        click.echo(f"{key.replace('_', ' '):<{width}}  {value}")


# --------------------------------------------------------------------------- convert
@click.command(context_settings=CONTEXT)
@click.argument("inputs", nargs=-1, required=True)
@click.option("-o", "--output", required=True, metavar="OUT",
              help="Output file (.npz, .pc2, .mdd) or directory for per-frame files.")
@click.option("--topology", "-t", metavar="FILE", help="Mesh file with the cells, for PC2/MDD input.")
@click.option("--format", "fmt", type=click.Choice(["obj", "ply", "off", "vtu"]),
              help="Per-frame file format when OUT is a directory (default obj).")
@user_errors
def convert(inputs: tuple[str, ...], output: str, topology: str | None, fmt: str | None) -> None:
    """Convert a sequence between formats, keeping vertex order and cells exactly.

    PC2 and MDD hold positions only: writing one also writes the topology next to it
    (OUT with .obj, or .vtu for tetrahedra), and reading one needs --topology.

    \b
    Examples:
      vcm convert seq/*.obj -o seq.pc2           # writes seq.pc2 and seq.obj
      vcm convert seq.pc2 -t seq.obj -o frames/  # frames/frame_00001.obj ...
      vcm convert cache.npz -o frames/ --format ply
    """
    from vcm.formats import write_sequence

    seq = read_inputs(inputs, topology)
    written = write_sequence(seq, output, fmt=fmt, progress=True)
    click.echo(f"wrote {seq.n_frames} frames to {output} ({len(written)} file(s))")
