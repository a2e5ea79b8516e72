"""``vcm encode`` / ``decode`` / ``latents`` / ``mix`` / ``interpolate``: the localized latent codes."""

from __future__ import annotations

import json

import click

from vcm.cli._common import (
    CONTEXT,
    load_bundle,
    load_frame,
    prim_option,
    read_inputs,
    user_errors,
    write_frames,
)


@click.command(context_settings=CONTEXT)
@click.argument("frames", nargs=-1, required=True)
@click.option("-m", "--model", required=True, metavar="MODEL.vcmm", help="Model bundle (full).")
@click.option("-o", "--output", required=True, metavar="LATENTS.npz", help="Latent file to write.")
@click.option("--topology", "-t", metavar="FILE", help="Mesh file with the cells, for PC2/MDD input.")
@prim_option
@user_errors
def encode(frames: tuple[str, ...], model: str, output: str, topology: str | None, prim: str | None) -> None:
    """Encode frames to latent codes [T, R, C], one row per latent vertex (+ a global row).

    The file is an .npz that numpy reads directly (`latents`, `latent_vertices`, ...; spec in
    docs/format.md): edit or blend rows there, then `vcm decode` it. Row i belongs to the
    latent vertex listed as `latent i` by `vcm latents`.

    \b
    Examples:
      vcm encode seq/*.obj -m body.vcmm -o codes.npz
      python -c "import numpy as np; d = dict(np.load('codes.npz')); ..."
      vcm decode codes.npz -m body.vcmm -o edited/
    """
    from tqdm.auto import tqdm

    from vcm.pipeline import encode_latents

    bundle = load_bundle(model)
    seq = read_inputs(frames, topology, prim)
    with tqdm(total=seq.n_frames, unit="fr", desc="encode", disable=seq.n_frames < 64) as bar:
        z = encode_latents(seq, bundle, output, progress=bar.update)
    click.echo(f"wrote {output}: {seq.n_frames} frames x {z.shape[1]} rows x {z.shape[2]} "
               "channels")


@click.command(context_settings=CONTEXT)
@click.argument("latents_path", metavar="LATENTS.npz")
@click.option("-m", "--model", required=True, metavar="MODEL.vcmm",
              help="Model bundle (full or decoder-only) that made the latents.")
@click.option("-o", "--output", required=True, metavar="OUT",
              help="Directory of per-frame meshes, or one .npz/.pc2/.mdd/.obj file.")
@click.option("--format", "fmt", type=click.Choice(["obj", "ply", "off"]), help="Per-frame format.")
@user_errors
def decode(latents_path: str, model: str, output: str, fmt: str | None) -> None:
    """Decode a latent file written by `vcm encode` (and maybe edited) back to meshes.

    \b
    Example:
      vcm decode codes.npz -m body.vcmm -o frames/
    """
    from vcm.formats import write_sequence
    from vcm.pipeline import decode_latents

    lat, decoded = decode_latents(latents_path, load_bundle(model))
    write_sequence(decoded, output, fmt=fmt)
    click.echo(f"wrote {lat.n_frames} frames to {output}")


@click.command(context_settings=CONTEXT)
@click.argument("model", metavar="MODEL.vcmm")
@click.option("--export", "export_path", metavar="RECEPTIVE.ply",
              help="Write the template coloured by the latent vertex that moves each vertex most "
                   "(also writes a PNG render next to it).")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
@user_errors
def latents(model: str, export_path: str | None, as_json: bool) -> None:
    """List a model's latent vertices and the region of the mesh each one governs.

    The autoencoder is fully convolutional: each latent vertex's code moves a region of the
    mesh around it. The region of a vertex is the latent vertex whose code moves it most
    (measured by perturbing each latent code through the decoder).

    \b
    Examples:
      vcm latents seq.vcmm
      vcm latents seq.vcmm --export receptive.ply
    """
    from vcm.pipeline import latent_regions

    bundle = load_bundle(model)
    rows, written = latent_regions(bundle, export_path)
    rows_note = ", ".join(written)
    if as_json:
        click.echo(json.dumps(rows))
    else:
        width = max([4] + [len(n) for n in bundle.latent_names if n])
        click.echo(f"{'latent':>6}  {'name':<{width}}  {'vertex':>7}  {'region':>7}  "
                   f"{'share':>6}  position")
        for r in rows:
            pos = " ".join(f"{x:.4g}" for x in r["position"])
            click.echo(f"{r['latent']:>6}  {r['name'] or '-':<{width}}  {r['vertex']:>7}  "
                       f"{r['region_vertices']:>7}  {100 * r['region_share']:>5.1f}%  {pos}")
    if export_path:
        click.echo(f"wrote {rows_note}", err=as_json)


@click.command(context_settings=CONTEXT)
@click.argument("a_path", metavar="A")
@click.argument("b_path", metavar="B")
@click.option("--take", required=True, metavar="I,NAME,..",
              help="Latent vertices (rows or names, see `vcm latents`) to take from B.")
@click.option("-m", "--model", required=True, metavar="MODEL.vcmm", help="Model bundle.")
@click.option("-o", "--output", required=True, metavar="OUT.obj", help="Mesh file to write.")
@user_errors
def mix(a_path: str, b_path: str, take: str, model: str, output: str) -> None:
    """Swap regions between two shapes: latent vertices --take from B, the rest from A.

    \b
    Examples:
      vcm mix pose_a.obj pose_b.obj --take 3,5 -m body.vcmm -o mixed.obj
      vcm mix pose_a.obj pose_b.obj --take left_foot -m body.vcmm -o mixed.obj
    """
    from vcm.pipeline import latent_rows, mix_frames

    bundle = load_bundle(model)
    rows = latent_rows(bundle, take, "--take")
    out = mix_frames(bundle, load_frame(a_path, bundle), load_frame(b_path, bundle), rows)
    write_frames(out, bundle, output)
    click.echo(f"wrote {output} (latent vertices {','.join(map(str, rows))} from {b_path})")


@click.command(context_settings=CONTEXT)
@click.argument("a_path", metavar="A")
@click.argument("b_path", metavar="B")
@click.option("--vertices", required=True, metavar="I,NAME,..",
              help="Latent vertices (rows or names, see `vcm latents`) to interpolate; the "
                   "others stay as in A.")
@click.option("--steps", type=int, default=10, show_default=True, help="Number of frames.")
@click.option("-m", "--model", required=True, metavar="MODEL.vcmm", help="Model bundle.")
@click.option("-o", "--output", required=True, metavar="OUT/", help="Directory (or .npz/.pc2).")
@click.option("--format", "fmt", type=click.Choice(["obj", "ply", "off"]), help="Per-frame format.")
@user_errors
def interpolate(a_path: str, b_path: str, vertices: str, steps: int, model: str, output: str,
                fmt: str | None) -> None:
    """Interpolate only some latent vertices from A to B, giving a localized motion.

    \b
    Example:
      vcm interpolate a.obj b.obj --vertices 3 --steps 10 -m body.vcmm -o arm/
    """
    from vcm.pipeline import interpolate_frames, latent_rows

    bundle = load_bundle(model)
    rows = latent_rows(bundle, vertices, "--vertices")
    out = interpolate_frames(bundle, load_frame(a_path, bundle), load_frame(b_path, bundle), rows, steps)
    write_frames(out, bundle, output, fmt)
    click.echo(f"wrote {steps} frames to {output}")
