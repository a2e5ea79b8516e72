"""``vcm train``: fit an autoencoder (or a PCA basis) for one topology."""

from __future__ import annotations

import os
from pathlib import Path

import click

from vcm.cli._common import CONTEXT, fmt_bytes, parse_landmarks, read_inputs, user_errors
from vcm.errors import InputError
from vcm.formats.atomic import check_outputs


@click.command(context_settings=CONTEXT)
@click.argument("frames", nargs=-1, required=True)
@click.option("-o", "--output", required=True, metavar="MODEL.vcmm", help="Model bundle to write.")
@click.option("--topology", "-t", metavar="FILE", help="Mesh file with the cells, for PC2/MDD input.")
@click.option("--config", "config_path", metavar="ARCH.json",
              help="Architecture file (blocks, stride, radius, M, channels, latent vertices).")
@click.option("--latent-vertices", metavar="I,J=NAME,..|@FILE|extremities[:N]",
              help="Put bottleneck (latent) vertices at these mesh vertex indices, optionally "
                   "named (7025=head; in a file: one 'INDEX NAME' per line); 'extremities:5' "
                   "picks the centre and 5 geodesic extremities (head, hands, feet of a body).")
@click.option("--epochs", type=int, help="Stop after this many epochs (default: until plateau).")
@click.option("--time-budget", type=float, metavar="SECONDS", help="Stop training after this long.")
@click.option("--val-fraction", type=float, default=0.1, show_default=True,
              help="Share of frames held out for validation.")
@click.option("--laplacian", type=float, default=0.0, show_default=True,
              help="Weight of the L1 Laplacian loss (the paper's high-resolution setting).")
@click.option("--lr", type=float, help="Peak learning rate (default from the schedule).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed for sampling, split, init.")
@click.option("--resume", metavar="CHECKPOINT", help="Continue from a training checkpoint.")
@click.option("--decoder-budget", type=click.IntRange(0), default=512 * 1024, show_default=True,
              metavar="BYTES",
              help="Compact model without a kept correction: keep only the linear components "
                   "whose decoder fits BYTES (cells and template included); 0: no limit.")
@click.option("--full", is_flag=True,
              help="Keep the float32 model (default: the compact one, integer weights and zlib: "
                   "about 10x smaller decoders for about +2 % error).")
@click.option("--float16", is_flag=True, help="With --full: store weights as float16 (half the size).")
@click.option("--device", help="torch device (default: cuda when available, else cpu).")
@click.option("--bits", "weight_bits", type=click.IntRange(2, 16), metavar="N", default=8, show_default=True,
              help="Compact model: the convolution weights as N-bit integers with per-tensor "
                   "scales (the linear path's basis is rounded by row energy).")
@click.option("--pca", "pca_components", type=int, metavar="K",
              help="Fit a K-component PCA basis instead of the autoencoder (seconds, no torch; "
                   "a .vcmm of kind pca that compress -m takes).")
@click.option("--force", is_flag=True, help="Write over an existing OUTPUT.")
@user_errors
def train(frames: tuple[str, ...], output: str, topology: str | None, config_path: str | None,
          latent_vertices: str | None, epochs: int | None, time_budget: float | None,
          val_fraction: float, laplacian: float, lr: float | None, seed: int, resume: str | None,
          decoder_budget: int, full: bool, float16: bool, device: str | None, weight_bits: int,
          pca_components: int | None, force: bool) -> None:
    """Fit a fully convolutional mesh autoencoder to a sequence and save a model bundle.

    The architecture follows the paper (vcConv / vcTransConv residual blocks with vdDownRes /
    vdUpRes, stride 2, radius 2, 9 latent channels); the number of blocks is derived from the
    mesh size so the latent stays small. Training holds out --val-fraction of the frames,
    keeps the best-validation weights and stops at a plateau. The bundle holds the ONNX
    encoder and decoder, the cells, the topology hash and the training record.

    With --latent-vertices the codes become handles: each latent vertex's row governs the
    region of the mesh nearest to it (see `vcm latents`, `vcm mix`, `vcm interpolate`): the
    coarse decoder blocks connect vertices of one region only, so editing one row leaves the
    rest of the mesh alone (model config `seam_levels`).

    \b
    Examples:
      vcm train seq/*.obj -o seq.vcmm
      vcm train cache.pc2 -t rest.obj -o cache.vcmm --time-budget 600
      vcm train seq/*.obj -o m.vcmm --latent-vertices @landmarks.txt   # lines "7025 head"
      vcm train seq/*.obj -o m.vcmm --latent-vertices 1121=torso,7025=head
      vcm train seq/*.obj -o m.vcmm --latent-vertices extremities:5
    """
    from vcm import pipeline

    if float16 and not full:
        raise InputError("--float16 applies to the full model: add --full (the default model is "
                         "compact, integer weights)")
    seq = read_inputs(frames, topology)
    check_outputs([output], frames, force=force)
    if pca_components is not None:
        pca = pipeline.fit_pca(seq, k=pca_components)
        pca.save(output)
        click.echo(f"wrote {output} ({fmt_bytes(os.path.getsize(output))}); PCA with {pca.k} "
                   f"components, latent 1 x {pca.k}")
        return

    if latent_vertices and latent_vertices.startswith("extremities"):
        _, _, count = latent_vertices.partition(":")
        if count and not count.isdigit():
            raise InputError(f"--latent-vertices extremities:N needs a whole number, got {count!r}")
        keep = pipeline.extremity_vertices(seq, int(count or 5))
        names: dict[int, str] = {}
    else:
        keep, names = parse_landmarks(latent_vertices, "--latent-vertices")
    bundle = pipeline.train_model(
        seq, config=config_path, latent_vertices=keep, val_fraction=val_fraction, epochs=epochs,
        time_budget=time_budget, lr=lr, laplacian_weight=laplacian, seed=seed, resume=resume,
        latent_names=names, progress=True, device=device, float16=float16,
        checkpoint=str(Path(output).with_suffix(".ckpt")),
    )
    if not full:
        bundle = bundle.compact(weight_bits, max_decoder_bytes=decoder_budget or None)
    bundle.save(output)
    record = bundle.metadata.get("training", {})
    if "linear_components_kept" in bundle.metadata:
        click.echo(f"decoder budget {fmt_bytes(decoder_budget)}: kept the "
                   f"{bundle.metadata['linear_components_kept']} highest-energy of "
                   f"{len(record.get('latent_rms', []))} linear components (--decoder-budget 0 keeps all)")
    click.echo(f"wrote {output} ({fmt_bytes(os.path.getsize(output))}); latent "
               f"{bundle.latent_shape[0]} x {bundle.latent_shape[1]}; validation mean error "
               f"{record.get('val_error', float('nan')):.4g} "
               f"({record.get('val_error_percent_bbox', float('nan')):.4g} % of bbox diagonal)")
