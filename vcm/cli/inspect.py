"""``vcm info`` and ``vcm convert``: look at inputs and change their format."""

from __future__ import annotations

import json

import click

from vcm.cli._common import CONTEXT, prim_option, read_inputs, show_progress, user_errors
from vcm.formats.atomic import check_outputs


@click.command(context_settings=CONTEXT)
@click.argument("paths", nargs=-1, required=True)
@click.option("--topology", "-t", metavar="FILE", help="Mesh file with the cells, for PC2/MDD input.")
@prim_option
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of text.")
@user_errors
def info(paths: tuple[str, ...], topology: str | None, prim: str | None, as_json: bool) -> None:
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
    from vcm.pipeline import describe

    data = describe(paths, topology=topology, prim=prim)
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
              help="Output file (.npz, .pc2, .mdd, .usd, .tar.xz) or directory for per-frame files.")
@click.option("--topology", "-t", metavar="FILE", help="Mesh file with the cells, for PC2/MDD input.")
@prim_option
@click.option("--format", "fmt", type=click.Choice(["obj", "ply", "off", "vtu"]),
              help="Per-frame file format when OUT is a directory (default obj).")
@click.option("--first-frame", type=click.IntRange(min=0), metavar="N",
              help="Number in the first frame's file name (per-frame output). Default: the first "
                   "input frame's own number when the inputs are numbered frame files without gaps "
                   "(1.obj ..., shot_0101.obj ...), else 1.")
@click.option("--name", "name_pattern", metavar="PATTERN",
              help="Per-frame file names, with the frame number as {frame}: 'shot_{frame:04d}.obj' "
                   "(default frame_{frame:05d}.obj).")
@click.option("--force", is_flag=True, help="Write into a non-empty output folder or over an existing file.")
@user_errors
def convert(inputs: tuple[str, ...], output: str, topology: str | None, prim: str | None, fmt: str | None,
            first_frame: int | None, name_pattern: str | None, force: bool) -> None:
    """Convert a sequence between formats, keeping vertex order and cells exactly.

    PC2 and MDD hold positions only: writing one also writes the topology next to it
    (OUT with .obj, or .vtu for tetrahedra), and reading one needs --topology.

    \b
    Examples:
      vcm convert seq/*.obj -o seq.pc2           # writes seq.pc2 and seq.obj
      vcm convert seq.pc2 -t seq.obj -o frames/  # frames/frame_00001.obj ...
      vcm convert shot/*.obj -o ply/ --format ply # 1001.obj ... -> ply/frame_01001.ply ...
      vcm convert cache.npz -o frames/ --name 'cloth.{frame:04d}.ply' --first-frame 1001
    """
    from vcm.formats import write_sequence
    from vcm.formats.frames import first_frame_number

    check_outputs([output], inputs, force=force)
    seq = read_inputs(inputs, topology, prim)
    if first_frame is None:
        number = first_frame_number(seq.frame_names)
        first_frame = 1 if number is None else number
    written = write_sequence(seq, output, fmt=fmt, progress=show_progress(), first_frame=first_frame,
                             name=name_pattern)
    click.echo(f"wrote {seq.n_frames} frames to {output} ({len(written)} file(s))")
