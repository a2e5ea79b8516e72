"""The ``vcm`` command line: the group and its commands, one module per command group.

Every command turns a :class:`vcm.errors.VcmError` into one line on stderr and exit status 2.
Heavy imports (torch, onnxruntime) happen inside the commands that need them so that
``vcm --help`` and ``vcm info`` stay fast and decoding never imports torch.
"""

from __future__ import annotations

import click

from vcm import __version__
from vcm.cli import archive, codec, inspect, latents, train
from vcm.cli._common import CONTEXT, PRIM_META


@click.group(context_settings=CONTEXT)
@click.version_option(__version__, "--version", prog_name="vcm")
def main() -> None:
    """vcm: compress registered mesh sequences (and learn per-topology autoencoders for them).

    A registered sequence is many frames that share one topology: same vertices in the same
    order, same faces or tetrahedra; only positions change (performance capture, character
    animation, cloth / soft-body / FEM caches).

    \b
    Typical session:
      vcm info seq/*.obj                  # counts, topology hash, bounding box
      vcm compress seq/*.obj -o seq.vcm   # no model needed: within Draco 11-bit's error
      vcm decompress seq.vcm -o out/      # the stream holds the mesh
      vcm decompress seq.vcm -o out/ --frames 10:20   # frame_00011.obj ... frame_00020.obj
      vcm compress seq/*.obj -o seq.vcm --lossless    # every float32 bit back
      vcm train seq/*.obj -o seq.vcmm     # an autoencoder (or --pca K) for this topology
      vcm compress seq/*.obj -m seq.vcmm -o seq.vcm --max-error 0.01%
      vcm bench seq/*.obj -m seq.vcmm     # rate-distortion vs Draco, SZ3, ZFP, PCA, delta

    Inputs: OBJ / PLY / OFF frame sets (files, a directory or a .tar.xz of frames), NPZ, PC2
    and MDD point caches (with --topology FILE), Gmsh .msh, VTK .vtu/.vtk and USD
    (.usd/.usda/.usdc, with usd-core; --prim chooses the mesh). Errors are one line on stderr
    with exit status 2; outputs are never left half-written, never overwrite an input, and a
    non-empty output folder needs --force.
    """


for _command in (inspect.info, inspect.convert, train.train, codec.compress, codec.decompress, codec.bench,
                 archive.archive, latents.encode, latents.decode, latents.latents, latents.mix,
                 latents.interpolate):
    main.add_command(_command)


# --------------------------------------------------------------------------- --prim
def _keep_prim(ctx: click.Context, param: click.Parameter, value: str | None) -> None:
    if value is not None:
        ctx.meta[PRIM_META] = value  # read by read_inputs, the command's only reader


# A USD stage can hold several meshes: the commands that read sequences take --prim. Those of
# this package declare it and pass it to read_sequence; a command that reads through
# read_inputs without declaring it (train) gets it here. `vcm archive` reads its sources in
# vcm.archive (and on Dask workers), which take no prim: it gets none rather than one it ignores.
for _name, _command in main.commands.items():
    _names = {p.name for p in _command.params}
    if "topology" in _names and "prim" not in _names and _name != "archive":
        _command.params.append(click.Option(
            ["--prim"], metavar="/PATH", expose_value=False, callback=_keep_prim,
            help="USD input: the mesh prim to read (needed when the stage has several "
                 "animated meshes)."))


if __name__ == "__main__":  # pragma: no cover
    main()
