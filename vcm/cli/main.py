"""The ``vcm`` command line: parses arguments and calls vcm.formats, vcm.models and vcm.codec.

Every command turns a :class:`vcm.errors.VcmError` into one line on stderr and exit status 2.
Heavy imports (torch, onnxruntime) happen inside the commands that need them so that
``vcm --help`` and ``vcm info`` stay fast and decoding never imports torch.
"""

from __future__ import annotations

import functools
import json
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from vcm import __version__
from vcm.errors import InputError, VcmError
from vcm.formats.atomic import check_outputs

EXIT_USER_ERROR = 2


def _user_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Print user errors as one line and exit 2; keep tracebacks for real bugs."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except VcmError as err:
            click.echo(f"vcm: error: {err}", err=True)
            sys.exit(EXIT_USER_ERROR)
        except BrokenPipeError:  # the reader went away (`vcm info ... | head`): not an error
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            sys.exit(1)
        except OSError as err:  # disk full, permission denied, missing directory
            where = f"{err.filename}: " if err.filename else ""
            click.echo(f"vcm: error: {where}{err.strerror or err}", err=True)
            sys.exit(EXIT_USER_ERROR)
        except KeyboardInterrupt:
            click.echo("vcm: interrupted; no output was written", err=True)
            sys.exit(130)

    return wrapper


_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_.-]*$")


def _parse_landmarks(text: str | None, what: str) -> tuple[list[int] | None, dict[int, str]]:
    """Latent-vertex placement with optional names: ``"3,5=head,9"``, or ``"@file"`` whose
    lines are ``INDEX [NAME]`` (or several bare indices), ``#`` comments. Returns the indices
    and ``{index: name}``."""
    if text is None:
        return None, {}
    if text.startswith("@"):
        path = text[1:]
        try:
            raw = Path(path).read_text()
        except OSError as err:
            raise InputError(f"cannot read {what} list: {err.strerror}", path) from None
        items = []
        for line in raw.splitlines():
            toks = line.split("#", 1)[0].replace(",", " ").split()
            if len(toks) == 2 and not toks[1].lstrip("-").isdigit():
                items.append(f"{toks[0]}={toks[1]}")
            else:
                items.extend(toks)
    else:
        items = [t.strip() for t in text.split(",") if t.strip()]
    indices, names = [], {}
    for item in items:
        idx, _, name = item.partition("=")
        try:
            i = int(idx)
        except ValueError:
            raise InputError(f"{what} must be vertex indices (optionally INDEX=NAME), got "
                             f"{item!r}") from None
        if name:
            if not _NAME.match(name):
                raise InputError(f"{what}: {name!r} is not a usable name (letters, digits, "
                                 "_ . -, not starting with a digit)")
            if name in names.values():
                raise InputError(f"{what}: the name {name!r} is given twice")
            names[i] = name
        indices.append(i)
    return indices, names


def _parse_rows(text: str, bundle: Any, what: str) -> list[int]:
    """``"3,head"`` → latent rows, by index or by the names stored in the model."""
    rows = [bundle.latent_row(t.strip()) for t in text.split(",") if t.strip()]
    if not rows:
        raise InputError(f"{what} needs at least one latent vertex")
    return rows


def _parse_range(text: str | None) -> tuple[int, int | None]:
    """``"100:200"`` → (100, 200); ``"100:"`` → (100, None); ``"7"`` → (7, 8)."""
    if not text:
        return 0, None
    try:
        if ":" not in text:
            i = int(text)
            return i, i + 1
        a, b = text.split(":", 1)
        return (int(a) if a else 0), (int(b) if b else None)
    except ValueError:
        raise InputError(f"--frames must look like START:STOP, got {text!r}") from None


def _read(paths: tuple[str, ...], topology: str | None):
    from vcm.formats import read_sequence

    return read_sequence(list(paths), topology=topology)


def _is_latent_file(path: str) -> bool:
    from vcm.formats.latent_file import is_latent_file

    return is_latent_file(path)


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.2f} {unit}"
        n /= 1024
    return f"{n:.2f} GiB"


CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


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
      vcm train seq/*.obj -o seq.vcmm     # an autoencoder (or --pca K) for this topology
      vcm compress seq/*.obj -m seq.vcmm -o seq.vcm --max-error 0.01%
      vcm bench seq/*.obj -m seq.vcmm     # rate-distortion vs Draco, SZ3, ZFP, PCA, delta

    Inputs: OBJ / PLY / OFF frame sets (files, a directory or a .tar.xz of frames), NPZ, PC2
    and MDD point caches (with --topology FILE), Gmsh .msh, VTK .vtu/.vtk and USD
    (.usd/.usda/.usdc, with usd-core; --prim chooses the mesh). Errors are one line on stderr
    with exit status 2; outputs are never left half-written, never overwrite an input, and a
    non-empty output folder needs --force.
    """


# --------------------------------------------------------------------------- info
@main.command(context_settings=CONTEXT)
@click.argument("paths", nargs=-1, required=True)
@click.option("--topology", "-t", metavar="FILE", help="Mesh file with the cells, for PC2/MDD input.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of text.")
@_user_errors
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
    elif len(paths) == 1 and paths[0].endswith(".npz") and _is_latent_file(paths[0]):
        from vcm.formats.latent_file import read_latents

        data = read_latents(paths[0]).info()
    else:
        seq = _read(paths, topology)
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
@main.command(context_settings=CONTEXT)
@click.argument("inputs", nargs=-1, required=True)
@click.option("-o", "--output", required=True, metavar="OUT",
              help="Output file (.npz, .pc2, .mdd) or directory for per-frame files.")
@click.option("--topology", "-t", metavar="FILE", help="Mesh file with the cells, for PC2/MDD input.")
@click.option("--format", "fmt", type=click.Choice(["obj", "ply", "off", "vtu"]),
              help="Per-frame file format when OUT is a directory (default obj).")
@_user_errors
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

    seq = _read(inputs, topology)
    written = write_sequence(seq, output, fmt=fmt, progress=True)
    click.echo(f"wrote {seq.n_frames} frames to {output} ({len(written)} file(s))")


# --------------------------------------------------------------------------- train
@main.command(context_settings=CONTEXT)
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
@click.option("--float16", is_flag=True, help="Store weights as float16 (half the bundle size).")
@click.option("--device", help="torch device (default: cuda when available, else cpu).")
@click.option("--bits", "weight_bits", type=click.IntRange(2, 16), metavar="N",
              help="Store the weights as N-bit integers with per-tensor scales and compress the "
                   "bundle (8: about 4x smaller decoders for +0.4 % error on the demo cache).")
@click.option("--pca", "pca_components", type=int, metavar="K",
              help="Fit a K-component PCA basis instead of the autoencoder (seconds, no torch; "
                   "a .vcmm of kind pca that compress -m takes).")
@_user_errors
def train(frames: tuple[str, ...], output: str, topology: str | None, config_path: str | None,
          latent_vertices: str | None, epochs: int | None, time_budget: float | None,
          val_fraction: float, laplacian: float, lr: float | None, seed: int, resume: str | None,
          float16: bool, device: str | None, weight_bits: int | None,
          pca_components: int | None) -> None:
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
    import dataclasses

    seq = _read(frames, topology)
    if pca_components is not None:
        from vcm.models.pca_bundle import PCABundle

        if pca_components < 1:
            raise InputError(f"--pca must be at least 1, got {pca_components}")
        check_outputs([output], frames)
        pca = PCABundle.fit(seq.positions, seq.topology, pca_components)
        pca.save(output)
        click.echo(f"wrote {output} ({_fmt_bytes(os.path.getsize(output))}); PCA with {pca.k} "
                   f"components, latent 1 x {pca.k}")
        return

    from vcm.models import ModelConfig
    from vcm.models import train as train_model

    config = ModelConfig.load(config_path) if config_path else ModelConfig()
    if latent_vertices and latent_vertices.startswith("extremities"):
        from vcm.models.latent_edit import geodesic_extremities

        _, _, count = latent_vertices.partition(":")
        if count and not count.isdigit():
            raise InputError(f"--latent-vertices extremities:N needs a whole number, got {count!r}")
        keep = geodesic_extremities(seq.read(0, 1)[0], seq.topology.edges(), int(count or 5)).tolist()
        names: dict[int, str] = {}
    else:
        keep, names = _parse_landmarks(latent_vertices, "--latent-vertices")
    if keep is not None:
        bad = [i for i in keep if not 0 <= i < seq.n_vertices]
        if bad:
            raise InputError(f"--latent-vertices {bad[0]} is not a vertex index "
                             f"(the mesh has {seq.n_vertices} vertices)")
        config = dataclasses.replace(config, latent_vertices=keep)
    bundle = train_model(
        seq.positions, seq.topology, config, val_fraction=val_fraction, epochs=epochs,
        time_budget=time_budget, lr=lr, laplacian_weight=laplacian, seed=seed, resume=resume,
        latent_names=names, progress=True, device=device, float16=float16,
        checkpoint=str(Path(output).with_suffix(".ckpt")),
    )
    if weight_bits is not None:
        bundle = bundle.compact(weight_bits)
    bundle.save(output)
    record = bundle.metadata.get("training", {})
    click.echo(f"wrote {output} ({_fmt_bytes(os.path.getsize(output))}); latent "
               f"{bundle.latent_shape[0]} x {bundle.latent_shape[1]}; validation mean error "
               f"{record.get('val_error', float('nan')):.4g} "
               f"({record.get('val_error_percent_bbox', float('nan')):.4g} % of bbox diagonal)")


def _load_bundle(model: str | None, stream: Any = None):
    """The bundle ``-m`` names (see :func:`vcm.pipeline.resolve_model`)."""
    from vcm.pipeline import resolve_model

    bundle = resolve_model(model, stream)
    if bundle is None:
        raise InputError("this command needs a model: give -m MODEL.vcmm")
    return bundle


# --------------------------------------------------------------------------- compress
@main.command(context_settings=CONTEXT)
@click.argument("inputs", nargs=-1, required=True)
@click.option("-o", "--output", required=True, metavar="OUT.vcm", help="Stream to write.")
@click.option("--max-error", metavar="E|P%",
              help="Every decoded coordinate within E of the input (data units), or within P "
                   "percent of the bounding-box diagonal (e.g. 0.01%). Default: Draco's 11-bit "
                   "quantisation error, E = largest bbox extent / (2^11 - 1) / 2.")
@click.option("-m", "--model", metavar="MODEL.vcmm",
              help="Model bundle trained for this topology (kept outside the stream).")
@click.option("--model-kind", type=click.Choice(["auto", "none", "pca", "ae"]), default="auto",
              show_default=True,
              help="Without -m: none = positions predicted from earlier frames and decoded "
                   "neighbours only; pca = fit a PCA basis here (K of 8/16/32 by estimated "
                   "size) and embed it; ae = train an autoencoder here and embed its decoder; "
                   "auto = pca when the sequence has 500+ frames and it is estimated smaller, "
                   "else none (below that a model never paid for its own bytes, docs/codec.md).")
@click.option("--train", "train_here", is_flag=True, help="Same as --model-kind ae.")
@click.option("--topology", "-t", metavar="FILE", help="Mesh file with the cells, for PC2/MDD input.")
@click.option("--lossy", is_flag=True,
              help="Latents only, NO error bound (smallest, needs a model): the decoded error is "
                   "the model's own.")
@click.option("--mean-error", type=float, metavar="E",
              help="Latents only (no bound): target mean per-vertex error, in data units.")
@click.option("--rate", type=float, metavar="BPVF",
              help="Latents only (no bound): target bits per vertex per frame.")
@click.option("--step", type=float, help="Latent quantisation step (advanced).")
@click.option("--temporal", type=click.Choice(["auto", "on", "off"]), default="auto",
              show_default=True, help="Code latents as differences from the previous frame.")
@click.option("--chunk", "chunk_frames", type=int,
              help="Frames per independently decodable chunk (default 64, fewer for very large "
                   "meshes).")
@click.option("--time-budget", type=float, metavar="SECONDS", help="With --model-kind ae: training time.")
@_user_errors
def compress(inputs: tuple[str, ...], output: str, max_error: str | None, model: str | None,
             model_kind: str, train_here: bool, topology: str | None, lossy: bool,
             mean_error: float | None, rate: float | None, step: float | None, temporal: str,
             chunk_frames: int | None, time_budget: float | None) -> None:
    """Compress a sequence into a .vcm stream; no model needed.

    By default every coordinate of every decoded frame is within Draco's 11-bit error of the
    input, and the stream holds the mesh, so `vcm decompress` needs nothing else. Positions
    are predicted from the previous frames and from the neighbours already decoded in the
    same frame (and, with -m, from the model's reconstruction), chunk by chunk, keeping
    whichever codes smallest. The stream records the topology hash (and the model hash), so
    a model for another mesh is refused.

    \b
    Examples:
      vcm compress seq/*.obj -o seq.vcm                      # bounded at Draco-11's error
      vcm compress seq/*.obj -o seq.vcm --max-error 0.01%    # of the bbox diagonal
      vcm compress seq/*.obj -m seq.vcmm -o seq.vcm --max-error 0.5
      vcm compress seq/*.obj -m seq.vcmm -o seq.vcm --lossy  # latents only, no bound
      vcm compress cache.npz --model-kind ae -o cache.vcm    # train and embed a decoder
    """
    from vcm.pipeline import compress_sequence, resolve_model

    if sum(x is not None for x in (step, mean_error, rate)) > 1:
        raise InputError("give at most one of --step, --mean-error, --rate")
    if train_here:
        model_kind = "ae"
    if model and model_kind == "ae":
        raise InputError("give either -m MODEL or --train / --model-kind ae, not both")
    for name, value in (("--step", step), ("--mean-error", mean_error), ("--rate", rate)):
        if value is not None and not value > 0:
            raise InputError(f"{name} must be positive, got {value}")
    check_outputs([output], inputs)
    seq = _read(inputs, topology)
    bundle = resolve_model(model) if model else None
    choice = compress_sequence(
        seq, output, model=bundle, model_kind=model_kind, max_error=max_error, mean_error=mean_error,
        rate=rate, step=step, lossy=lossy, temporal=temporal, chunk_frames=chunk_frames,
        time_budget=time_budget, progress=True,
    )
    report = choice.report
    bound = (f"every coordinate within {report.max_error_bound:.4g}" if report.max_error_bound
             else "NO error bound (latents only)")
    codings = ", ".join(f"{n} x{c}" for n, c in sorted(report.temporal.items()))
    click.echo(
        f"wrote {output}: {report.frames} frames, {_fmt_bytes(report.bytes)}, "
        f"{report.bpvf:.3f} bits/vertex/frame; {bound}; mean error {report.mean_error:.4g} "
        f"({report.mean_error_pct:.4f} % of bbox diagonal), max {report.max_error:.4g}; "
        f"model: {choice.kind}; chunks: {codings}")
    if choice.note:
        click.echo(f"  ({choice.note})")


# --------------------------------------------------------------------------- archive
@main.command(context_settings=CONTEXT)
@click.argument("sources", nargs=-1, required=True)
@click.option("-o", "--output", required=True, metavar="ARCHIVE/",
              help="Archive directory (created; a rerun adds what is missing).")
@click.option("--max-error", type=float, metavar="E",
              help="Bound on every decoded coordinate, in data units (same for every cache).")
@click.option("--max-error-percent", type=float, default=0.1, show_default=True, metavar="P",
              help="Without --max-error: bound each cache by P % of its bounding-box diagonal.")
@click.option("-m", "--model", "models", multiple=True, metavar="MODEL.vcmm",
              help="Use this model for caches of its topology (repeatable); others get one "
                   "trained per topology.")
@click.option("--time-budget", type=float, metavar="SECONDS",
              help="Training time per new topology (default: the trainer's).")
@click.option("--config", "config_path", metavar="ARCH.json", help="Architecture for training.")
@click.option("--topology", "-t", metavar="FILE", help="Cells for PC2/MDD sources.")
@click.option("--embed-model", is_flag=True,
              help="Embed the decoder in every stream (self-contained, larger).")
@click.option("--keep-encoders", is_flag=True,
              help="Keep full models (not just decoders) so later runs can add caches of the "
                   "same topology without training again.")
@click.option("--epochs", type=click.IntRange(min=1), metavar="N",
              help="Train exactly N epochs per new topology (reproducible; with --time-budget, "
                   "whichever ends first).")
@click.option("--scheduler", metavar="tcp://HOST:PORT",
              help="Run the tasks on this running dask.distributed cluster (needs vcm[dask]; "
                   "sources and ARCHIVE/ must be on a filesystem every worker sees).")
@click.option("--workers", type=click.IntRange(min=1), metavar="N",
              help="Run the tasks on a local Dask cluster of N worker processes.")
@_user_errors
def archive(sources: tuple[str, ...], output: str, max_error: float | None,
            max_error_percent: float, models: tuple[str, ...], time_budget: float | None,
            config_path: str | None, topology: str | None, embed_model: bool,
            keep_encoders: bool, epochs: int | None, scheduler: str | None,
            workers: int | None) -> None:
    """Archive many simulation caches: one model per topology, one verified stream per cache.

    Each SOURCE is one sequence (a cache file, an archive of frames or a directory of
    frames). Caches are grouped by topology; each group gets the model given with -m or one
    trained on its frames (compact float16 network; ARCHIVE/models/ keeps its decoder, or the
    whole model with --keep-encoders). Every stream is error-bounded and decoded again
    and compared with its source before it is recorded in ARCHIVE/manifest.json, so a cache
    is either archived within the bound or reported as failed; sources are never modified.
    Rerunning skips caches whose source and stream are unchanged and reuses models a run
    that died had trained. Exit status 2 when any cache failed (the others are archived;
    failures are also listed in the manifest).

    One run at a time works on an archive: a second run on the same ARCHIVE/ waits until
    the first has finished (it says so), then does what is still missing.

    With --workers N or --scheduler, training (one task per new topology) and compression
    (one task per cache) run on Dask workers; this process alone writes the manifest.

    \b
    Examples:
      vcm archive sims/*.npz -o archive/
      vcm archive shots/*/ -o archive/ --max-error 0.001 --time-budget 900
      vcm archive sims/*.npz -o archive/ --workers 4
      vcm archive sims/*.npz -o /shared/archive/ --scheduler tcp://head:8786
      vcm decompress archive/shot_010.vcm -m archive/models/ -o shot_010/
    """
    from vcm.archive import archive as run_archive

    config = None
    if config_path:
        from vcm.models import ModelConfig

        config = ModelConfig.load(config_path)
    try:
        result = run_archive(list(sources), output, topology=topology, models=list(models),
                             max_error=max_error, max_error_percent=max_error_percent,
                             time_budget=time_budget, epochs=epochs, config=config,
                             embed_model=embed_model, keep_encoders=keep_encoders,
                             scheduler=scheduler, workers=workers,
                             log=lambda msg: click.echo(f"  {msg}", err=True))
    except KeyboardInterrupt:
        click.echo(f"vcm: interrupted; the caches finished so far are in "
                   f"{os.path.join(output, 'manifest.json')}; rerun to continue", err=True)
        sys.exit(130)
    rows = sorted(result.entries, key=lambda e: e.name)
    if rows:
        width = max(len(e.name) for e in rows)
        click.echo(f"{'cache':<{width}}  {'frames':>6}  {'source':>10}  {'stream':>10}  "
                   f"{'ratio':>7}  {'max error':>10}  {'bound':>10}")
        for e in rows:
            ratio = e.source_bytes / e.stream_bytes if e.stream_bytes else float("nan")
            click.echo(f"{e.name:<{width}}  {e.frames:>6}  {_fmt_bytes(e.source_bytes):>10}  "
                       f"{_fmt_bytes(e.stream_bytes):>10}  {ratio:>6.1f}x  {e.max_error:>10.4g}  "
                       f"{e.max_error_bound:>10.4g}")
    t = result.totals()
    click.echo(f"{len(result.written)} archived, {len(result.skipped)} unchanged, "
               f"{len(result.failed)} failed; {len(result.trained)} model(s) trained; sources "
               f"{_fmt_bytes(t['source_bytes'])} -> streams {_fmt_bytes(t['stream_bytes'])} + "
               f"models {_fmt_bytes(t['model_bytes'])} ({t['ratio']:.1f}x)")
    for src, msg in result.failed:
        named = os.path.basename(src.rstrip("/")) in msg
        click.echo(f"vcm: failed: {msg if named else f'{src}: {msg}'}", err=True)
    if result.failed:
        sys.exit(EXIT_USER_ERROR)


# --------------------------------------------------------------------------- decompress
@main.command(context_settings=CONTEXT)
@click.argument("stream_path", metavar="IN.vcm")
@click.option("-o", "--output", required=True, metavar="OUT",
              help="Directory for per-frame files, or a .npz / .pc2 / .mdd / .usd file.")
@click.option("-m", "--model", metavar="MODEL.vcmm|DIR",
              help="Model bundle, for streams made with -m (not needed when the stream embeds "
                   "its decoder or was made without a model), or a directory of bundles (the "
                   "one that made the stream is picked by its hash).")
@click.option("--frames", "frame_range", metavar="START:STOP", help="Decode only these frames.")
@click.option("--format", "fmt", type=click.Choice(["obj", "ply", "off", "vtu"]),
              help="Per-frame file format when OUT is a directory (default obj).")
@click.option("--force", is_flag=True,
              help="Write into a non-empty output folder or over an existing file (files vcm "
                   "did not write are never deleted).")
@_user_errors
def decompress(stream_path: str, output: str, model: str | None, frame_range: str | None,
               fmt: str | None, force: bool) -> None:
    """Decode a .vcm stream back to meshes registered to the original.

    Vertex order and faces are those of the original; --frames reads only the chunks it
    needs, and frames are decoded and written chunk by chunk (memory: one chunk). A model
    given with -m must be the one the stream was made with (its hash is checked).

    \b
    Examples:
      vcm decompress seq.vcm -o out/
      vcm decompress seq.vcm -o shot.pc2 --frames 100:200
      vcm decompress seq.vcm -m seq.vcmm -o out.npz
      vcm decompress archive/shot.vcm -m archive/models/ -o shot/   # finds the model by hash
    """
    from vcm.formats import write_sequence
    from vcm.pipeline import open_decoded

    start, stop = _parse_range(frame_range)
    check_outputs([output], [stream_path], force=force)
    seq = open_decoded(stream_path, model, start, stop)
    write_sequence(seq, output, fmt=fmt, progress=True)
    click.echo(f"decoded frames {start}:{start + seq.n_frames} of {stream_path} to {output}")


# --------------------------------------------------------------------------- bench
@main.command(context_settings=CONTEXT)
@click.argument("data", nargs=-1, required=True)
@click.option("-m", "--model", metavar="MODEL.vcmm", help="Autoencoder to include in the table.")
@click.option("--topology", "-t", metavar="FILE", help="Mesh file with the cells, for PC2/MDD input.")
@click.option("--test-fraction", type=float, default=0.2, show_default=True,
              help="Last share of frames used as unseen test frames (PCA is fit on the rest).")
@click.option("-o", "--output", metavar="PREFIX", default="bench", show_default=True,
              help="Writes PREFIX.md (table), PREFIX.png (rate-distortion plot), PREFIX.json (rows).")
@click.option("--quick", is_flag=True, help="Fewer rate points.")
@_user_errors
def bench(data: tuple[str, ...], model: str | None, topology: str | None, test_fraction: float,
          output: str, quick: bool) -> None:
    """Rate-distortion table and plot: vcm vs Draco (per frame) vs PCA vs temporal delta.

    All codecs run on the same test frames. Rates are bits per vertex per frame (bpvf),
    errors are mean and max per-vertex distance in data units and in % of the bounding-box
    diagonal; model and basis costs are also shown amortised over 1,000 frames.

    \b
    Examples:
      vcm bench seq/*.obj -m seq.vcmm -o docs/bench/seq
      vcm bench cache.npz --quick
    """
    from vcm.codec.bench import bench_sequence

    seq = _read(data, topology)
    bundle = _load_bundle(model) if model else None
    if bundle is not None:
        bundle.check_topology(seq.topology, what=seq.name or data[0])
    if not 0 < test_fraction < 1:
        raise InputError(f"--test-fraction must be between 0 and 1, got {test_fraction}")
    table = bench_sequence(seq.positions, seq.topology, bundle, test_fraction=test_fraction,
                           output_prefix=output, quick=quick, title=seq.name or data[0],
                           progress=lambda line: click.echo(f"  {line}", err=True))
    click.echo(table)
    click.echo(f"wrote {output}.md, {output}.png and {output}.json")


def _load_frame(path: str, bundle: Any):
    seq = _read((path,), None)
    bundle.check_topology(seq.topology, what=path)
    return seq.read(0, 1)


def _write_frames(positions: Any, bundle: Any, output: str, fmt: str | None = None) -> None:
    from vcm.formats import MeshSequence, write_sequence

    seq = MeshSequence.from_arrays(positions, bundle.topology, name=output)
    write_sequence(seq, output, fmt=fmt)


# --------------------------------------------------------------------------- localized latents
@main.command(context_settings=CONTEXT)
@click.argument("frames", nargs=-1, required=True)
@click.option("-m", "--model", required=True, metavar="MODEL.vcmm", help="Model bundle (full).")
@click.option("-o", "--output", required=True, metavar="LATENTS.npz", help="Latent file to write.")
@click.option("--topology", "-t", metavar="FILE", help="Mesh file with the cells, for PC2/MDD input.")
@_user_errors
def encode(frames: tuple[str, ...], model: str, output: str, topology: str | None) -> None:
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
    import numpy as np
    from tqdm.auto import tqdm

    from vcm.formats.latent_file import write_latents

    bundle = _load_bundle(model)
    seq = _read(frames, topology)
    bundle.check_topology(seq.topology, what=seq.name or frames[0])
    z = np.empty((seq.n_frames, *bundle.latent_shape), np.float32)
    with tqdm(total=seq.n_frames, unit="fr", desc="encode", disable=seq.n_frames < 64) as bar:
        for start, chunk in seq.chunks(256):
            z[start:start + len(chunk)] = bundle.encode(chunk)
            bar.update(len(chunk))
    write_latents(output, z, bundle.latent_vertices, bundle.has_global_row, bundle.decoder_hash,
                  seq.frame_names)
    click.echo(f"wrote {output}: {seq.n_frames} frames x {z.shape[1]} rows x {z.shape[2]} "
               "channels")


@main.command(context_settings=CONTEXT)
@click.argument("latents_path", metavar="LATENTS.npz")
@click.option("-m", "--model", required=True, metavar="MODEL.vcmm",
              help="Model bundle (full or decoder-only) that made the latents.")
@click.option("-o", "--output", required=True, metavar="OUT",
              help="Directory of per-frame meshes, or one .npz/.pc2/.mdd/.obj file.")
@click.option("--format", "fmt", type=click.Choice(["obj", "ply", "off"]), help="Per-frame format.")
@_user_errors
def decode(latents_path: str, model: str, output: str, fmt: str | None) -> None:
    """Decode a latent file written by `vcm encode` (and maybe edited) back to meshes.

    \b
    Example:
      vcm decode codes.npz -m body.vcmm -o frames/
    """
    from vcm.errors import TopologyMismatchError
    from vcm.formats.latent_file import read_latents

    lat = read_latents(latents_path)
    bundle = _load_bundle(model)
    if lat.model_hash != bundle.decoder_hash:
        raise TopologyMismatchError("these latents were made by another model (model hash "
                                    f"{lat.model_hash[:12]}..., {model} is "
                                    f"{bundle.decoder_hash[:12]}...)", latents_path)
    _write_frames(bundle.decode(lat.latents), bundle, output, fmt)
    click.echo(f"wrote {lat.n_frames} frames to {output}")


@main.command(context_settings=CONTEXT)
@click.argument("model", metavar="MODEL.vcmm")
@click.option("--export", "export_path", metavar="RECEPTIVE.ply",
              help="Write the template coloured by the latent vertex that moves each vertex most "
                   "(also writes a PNG render next to it).")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
@_user_errors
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
    from vcm.models.latent_edit import receptive_fields, write_receptive_mesh

    bundle = _load_bundle(model)
    fields = receptive_fields(bundle)
    rows = [{**r, "name": bundle.latent_names[r["latent"]]} for r in fields.table()]
    if export_path:
        written = write_receptive_mesh(bundle, fields, export_path)
        rows_note = ", ".join(str(p) for p in written)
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


@main.command(context_settings=CONTEXT)
@click.argument("a_path", metavar="A")
@click.argument("b_path", metavar="B")
@click.option("--take", required=True, metavar="I,NAME,..",
              help="Latent vertices (rows or names, see `vcm latents`) to take from B.")
@click.option("-m", "--model", required=True, metavar="MODEL.vcmm", help="Model bundle.")
@click.option("-o", "--output", required=True, metavar="OUT.obj", help="Mesh file to write.")
@_user_errors
def mix(a_path: str, b_path: str, take: str, model: str, output: str) -> None:
    """Swap regions between two shapes: latent vertices --take from B, the rest from A.

    \b
    Examples:
      vcm mix pose_a.obj pose_b.obj --take 3,5 -m body.vcmm -o mixed.obj
      vcm mix pose_a.obj pose_b.obj --take left_foot -m body.vcmm -o mixed.obj
    """
    from vcm.models.latent_edit import mix_latents

    bundle = _load_bundle(model)
    rows = _parse_rows(take, bundle, "--take")
    za = bundle.encode(_load_frame(a_path, bundle))
    zb = bundle.encode(_load_frame(b_path, bundle))
    out = bundle.decode(mix_latents(za, zb, rows, bundle.n_latent_vertices))
    _write_frames(out, bundle, output)
    click.echo(f"wrote {output} (latent vertices {','.join(map(str, rows))} from {b_path})")


@main.command(context_settings=CONTEXT)
@click.argument("a_path", metavar="A")
@click.argument("b_path", metavar="B")
@click.option("--vertices", required=True, metavar="I,NAME,..",
              help="Latent vertices (rows or names, see `vcm latents`) to interpolate; the "
                   "others stay as in A.")
@click.option("--steps", type=int, default=10, show_default=True, help="Number of frames.")
@click.option("-m", "--model", required=True, metavar="MODEL.vcmm", help="Model bundle.")
@click.option("-o", "--output", required=True, metavar="OUT/", help="Directory (or .npz/.pc2).")
@click.option("--format", "fmt", type=click.Choice(["obj", "ply", "off"]), help="Per-frame format.")
@_user_errors
def interpolate(a_path: str, b_path: str, vertices: str, steps: int, model: str, output: str,
                fmt: str | None) -> None:
    """Interpolate only some latent vertices from A to B, giving a localized motion.

    \b
    Example:
      vcm interpolate a.obj b.obj --vertices 3 --steps 10 -m body.vcmm -o arm/
    """
    from vcm.models.latent_edit import interpolate_latents

    if steps < 2:
        raise InputError(f"--steps must be at least 2, got {steps}")
    bundle = _load_bundle(model)
    rows = _parse_rows(vertices, bundle, "--vertices")
    za = bundle.encode(_load_frame(a_path, bundle))
    zb = bundle.encode(_load_frame(b_path, bundle))
    z = interpolate_latents(za, zb, rows, steps, bundle.n_latent_vertices)
    _write_frames(bundle.decode(z), bundle, output, fmt)
    click.echo(f"wrote {steps} frames to {output}")


# --------------------------------------------------------------------------- --prim
def _select_prim(ctx: click.Context, param: click.Parameter, value: str | None) -> None:
    from vcm.formats.usd import select_prim

    select_prim(value)
    ctx.call_on_close(lambda: select_prim(None))  # the choice ends with the command


# A USD stage can hold several meshes: every command that reads sequences (those taking
# --topology) takes --prim, which the USD reader reads (vcm.formats.usd.select_prim).
for _command in main.commands.values():
    if any(p.name == "topology" for p in _command.params):
        _command.params.append(click.Option(
            ["--prim"], metavar="/PATH", expose_value=False, callback=_select_prim,
            help="USD input: the mesh prim to read (needed when the stage has several "
                 "animated meshes)."))


if __name__ == "__main__":  # pragma: no cover
    main()
