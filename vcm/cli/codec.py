"""``vcm compress``, ``vcm decompress`` and ``vcm bench``: streams in and out, and how they compare."""

from __future__ import annotations

import click

from vcm.cli._common import (
    CONTEXT,
    fmt_bytes,
    load_bundle,
    parse_range,
    prim_option,
    read_inputs,
    show_progress,
    threads_option,
    user_errors,
)
from vcm.errors import InputError
from vcm.formats.atomic import check_outputs


@click.command(context_settings=CONTEXT)
@click.argument("inputs", nargs=-1, required=True)
@click.option("-o", "--output", required=True, metavar="OUT.vcm", help="Stream to write.")
@click.option("--max-error", metavar="E|P%",
              help="Every decoded coordinate within E of the input (data units), or within P "
                   "percent of the bounding-box diagonal (e.g. 0.01%). Default: Draco's 11-bit "
                   "quantisation error, E = largest bbox extent / (2^11 - 1) / 2. 0: lossless.")
@click.option("--lossless", is_flag=True,
              help="Every coordinate decodes bit for bit as read (float32): the same as --max-error 0.")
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
@prim_option
@click.option("--lossy", is_flag=True,
              help="Latents only, NO error bound (smallest, needs a model): the decoded error is "
                   "the model's own.")
@click.option("--mean-error", metavar="E|P%",
              help="Preview: the smallest self-contained stream whose mean per-vertex error is at "
                   "most E (data units) or P percent of the bbox diagonal (e.g. 0.5%). Tries no "
                   "model (at the coarsest bound that meets it), PCA fitted here and the -m model "
                   "(latents alone or with the bounded residual), embeds the winner's model, and "
                   "prints every candidate (docs/preview.md). --model-kind none/pca limits the "
                   "candidates.")
@click.option("--rate", type=float, metavar="BPVF",
              help="Latents only (no bound): target bits per vertex per frame.")
@click.option("--step", type=float, help="Latent quantisation step (advanced).")
@click.option("--temporal", type=click.Choice(["auto", "on", "off"]), default="auto",
              show_default=True, help="Code latents as differences from the previous frame.")
@click.option("--chunk", "chunk_frames", type=int,
              help="Frames per independently decodable chunk (default 64, fewer for very large "
                   "meshes).")
@click.option("--time-budget", type=float, metavar="SECONDS", help="With --model-kind ae: training time.")
@click.option("--warp", is_flag=True,
              help="Also try warp chunks (stream version 7): frames over the previous one moved by "
                   "per-segment affine maps. Where motion is large and the bound fine, 5-34 % "
                   "smaller; encoding there costs 10-15x the CPU (docs/bench/rate.md). 0.5.0 "
                   "cannot read such streams.")
@click.option("--force", is_flag=True, help="Write over an existing OUT.vcm.")
@threads_option
@user_errors
def compress(inputs: tuple[str, ...], output: str, max_error: str | None, lossless: bool, model: str | None,
             model_kind: str, train_here: bool, topology: str | None, prim: str | None, lossy: bool,
             mean_error: str | None, rate: float | None, step: float | None, temporal: str,
             chunk_frames: int | None, time_budget: float | None, warp: bool, force: bool,
             threads: int | None) -> None:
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
      vcm compress seq/*.obj -o seq.vcm --lossless           # bit-exact float32
      vcm compress poses/*.obj -o poses.vcm --warp           # large motion: smaller, slower
      vcm compress seq/*.obj -m seq.vcmm -o seq.vcm --max-error 0.5
      vcm compress seq/*.obj -m seq.vcmm -o seq.vcm --lossy  # latents only, no bound
      vcm compress cache.npz --model-kind ae -o cache.vcm    # train and embed a decoder
      vcm compress seq/*.obj -o seq.vcm --mean-error 0.5%    # preview: smallest at that mean
    """
    from vcm.pipeline import compress_sequence

    check_outputs([output], inputs, force=force)
    if mean_error is not None:
        _compress_preview(inputs, output, mean_error, model, model_kind, train_here, topology, prim, lossy,
                          max_error, lossless, rate, step, threads)
        return
    seq = read_inputs(inputs, topology, prim)
    bundle = load_bundle(model) if model else None
    kind = "ae" if train_here else model_kind
    # Training here takes minutes: its bar is worth showing in a log too.
    choice = compress_sequence(
        seq, output, model=bundle, model_kind=kind, max_error=max_error,
        rate=rate, step=step, lossy=lossy, lossless=lossless, temporal=temporal,
        chunk_frames=chunk_frames, time_budget=time_budget, progress=kind == "ae" or show_progress(),
        threads=threads, warp=warp,
    )
    report = choice.report
    if report.max_error_bound:
        bound = f"every coordinate within {report.max_error_bound:.4g}"
    elif report.max_error_bound == 0:
        bound = "lossless"
    else:
        bound = "NO error bound (latents only)"
    codings = ", ".join(f"{n} x{c}" for n, c in sorted(report.temporal.items()))
    click.echo(
        f"wrote {output}: {report.frames} frames, {fmt_bytes(report.bytes)}, "
        f"{report.bpvf:.3f} bits/vertex/frame; {bound}; mean error {report.mean_error:.4g} "
        f"({report.mean_error_pct:.4f} % of bbox diagonal), max {report.max_error:.4g}; "
        f"model: {choice.kind}; chunks: {codings}")
    if choice.note:
        click.echo(f"  ({choice.note})")


def _compress_preview(inputs: tuple[str, ...], output: str, mean_error: str, model: str | None, model_kind: str,
                      train_here: bool, topology: str | None, prim: str | None, lossy: bool,
                      max_error: str | None, lossless: bool, rate: float | None, step: float | None,
                      threads: int | None) -> None:
    """``vcm compress --mean-error``: every candidate measured, the smallest whole one written."""
    from vcm.pipeline import compress_to_mean_error

    clashes = [flag for flag, given in (("--max-error", max_error is not None), ("--lossless", lossless),
                                        ("--lossy", lossy), ("--rate", rate is not None),
                                        ("--step", step is not None)) if given]
    if clashes:
        raise InputError(f"--mean-error picks the coding itself: drop {', '.join(clashes)}")
    if train_here or model_kind == "ae":
        raise InputError("--mean-error does not train: make a model with `vcm train`, then give it with -m")
    kinds = {"auto": ("none", "pca", "ae"), "none": ("none",), "pca": ("pca",)}[model_kind]
    seq = read_inputs(inputs, topology, prim)
    bundle = load_bundle(model) if model else None
    if bundle is not None and model_kind != "auto":
        raise InputError(f"-m MODEL is a candidate of --model-kind auto only, not {model_kind}")
    result = compress_to_mean_error(seq, output, mean_error, model=bundle, kinds=kinds, threads=threads,
                                    progress=lambda line: click.echo(f"  {line}", err=True))
    chosen = result.chosen
    click.echo(f"candidates at a mean error of {result.target:.4g} ({result.target_pct:.4f} % of the bbox "
               f"diagonal), self-contained sizes (model embedded, counted once):")
    click.echo(result.table())
    click.echo(f"wrote {output}: {chosen.name}, {seq.n_frames} frames, {fmt_bytes(chosen.total_bytes)}, "
               f"{chosen.bpvf(seq.n_frames, seq.n_vertices):.4f} bits/vertex/frame; decoded mean error "
               f"{result.checked_mean_error:.4g} ({result.checked_mean_error_pct:.4f} % of bbox diagonal), max "
               f"{chosen.max_error:.4g}; decodes with `vcm decompress` alone")



@click.command(context_settings=CONTEXT)
@click.argument("stream_path", metavar="IN.vcm")
@click.option("-o", "--output", required=True, metavar="OUT",
              help="Directory for per-frame files, or a .npz / .pc2 / .mdd / .usd file.")
@click.option("-m", "--model", metavar="MODEL.vcmm|DIR",
              help="Model bundle, for streams made with -m (not needed when the stream embeds "
                   "its decoder or was made without a model), or a directory of bundles (the "
                   "one that made the stream is picked by its hash).")
@click.option("--frames", "frame_range", metavar="START:STOP",
              help="Decode only these frames (counted from 0, STOP excluded).")
@click.option("--format", "fmt", type=click.Choice(["obj", "ply", "off", "vtu"]),
              help="Per-frame file format when OUT is a directory (default obj).")
@click.option("--first-frame", type=click.IntRange(min=0), default=1, show_default=True, metavar="N",
              help="File number of the stream's first frame (frame i is numbered N+i, also in a "
                   "--frames range).")
@click.option("--name", "name_pattern", metavar="PATTERN",
              help="Per-frame file names, the frame number as {frame} with a width: "
                   "'shot_{frame:04d}.obj' (Houdini's shot_$F4.obj, Blender's shot_####.obj). "
                   "Default frame_{frame:05d}.obj.")
@click.option("--force", is_flag=True,
              help="Write into a non-empty output folder or over an existing file (files vcm "
                   "did not write are never deleted).")
@threads_option
@user_errors
def decompress(stream_path: str, output: str, model: str | None, frame_range: str | None,
               fmt: str | None, first_frame: int, name_pattern: str | None, force: bool,
               threads: int | None) -> None:
    """Decode a .vcm stream back to meshes registered to the original.

    Vertex order and faces are those of the original; --frames reads only the chunks it
    needs, and frames are decoded and written chunk by chunk (memory: one chunk). A model
    given with -m must be the one the stream was made with (its hash is checked).

    Per-frame files carry their frame's number in the whole sequence, from --first-frame
    (default 1: the stream's first frame is frame_00001.obj), so `--frames 10:20` writes
    frame_00011.obj ... frame_00020.obj, the names a full decode gives those frames. Frames
    compressed from 1.obj ... 222.obj come back under their own numbers; for 0.obj ... give
    --first-frame 0, for a shot starting at 1001 --first-frame 1001.

    \b
    Examples:
      vcm decompress seq.vcm -o out/
      vcm decompress seq.vcm -o shot.pc2 --frames 100:200
      vcm decompress seq.vcm -o shot/ --frames 10:20 --name 'shot_{frame:04d}.obj'
      vcm decompress seq.vcm -m seq.vcmm -o out.npz
      vcm decompress archive/shot.vcm -m archive/models/ -o shot/   # finds the model by hash
    """
    from vcm.pipeline import decompress_stream

    start, stop = parse_range(frame_range)
    check_outputs([output], [stream_path], force=force)
    seq, written = decompress_stream(stream_path, output, model=model, start=start, stop=stop, fmt=fmt,
                                     first_frame=first_frame, name=name_pattern, threads=threads,
                                     progress=show_progress())
    files = f" ({written[0].name} ... {written[-1].name})" if len(written) > 1 else ""
    click.echo(f"decoded frames {start}:{start + seq.n_frames} of {stream_path} to {output}{files}")


# --------------------------------------------------------------------------- bench
@click.command(context_settings=CONTEXT)
@click.argument("data", nargs=-1, required=True)
@click.option("-m", "--model", metavar="MODEL.vcmm", help="Autoencoder to include in the table.")
@click.option("--topology", "-t", metavar="FILE", help="Mesh file with the cells, for PC2/MDD input.")
@prim_option
@click.option("--test-fraction", type=float, default=0.2, show_default=True,
              help="Last share of frames used as unseen test frames (PCA is fit on the rest).")
@click.option("-o", "--output", metavar="PREFIX", default="bench", show_default=True,
              help="Writes PREFIX.md (table), PREFIX.png (rate-distortion plot), PREFIX.json (rows).")
@click.option("--quick", is_flag=True, help="Fewer rate points.")
@click.option("--frames-per-topology", type=click.IntRange(min=1), metavar="N",
              help="Count the model / PCA basis / mesh once over N frames of this topology in the rates "
                   "(default: the sequence's own frame count).")
@click.option("--table", "fixed_table", is_flag=True,
              help="The fixed comparison table at Draco-11's bound instead of the curves (side "
                   "bytes over 1,000 frames).")
@user_errors
def bench(data: tuple[str, ...], model: str | None, topology: str | None, prim: str | None,
          test_fraction: float, output: str, quick: bool, frames_per_topology: int | None,
          fixed_table: bool) -> None:
    """Rate-distortion curves, 0.01 % to 2 % mean error: vcm (no model, + PCA, + -m's model),
    Draco per frame, SZ3, ZFP, PCA alone and temporal delta coding, on one plot.

    All codecs run on the same test frames (the last --test-fraction; PCA is fitted on the
    rest). Rates are bits per vertex per frame (bpvf) with the model, basis and mesh counted
    once over --frames-per-topology frames; errors are mean and max per-vertex distance in data
    units and in % of the bounding-box diagonal. Codecs whose package is missing are named.

    \b
    Examples:
      vcm bench seq/*.obj -m seq.vcmm -o docs/bench/seq
      vcm bench cache.npz --quick --frames-per-topology 1000
    """
    from vcm.pipeline import bench as run_bench

    seq = read_inputs(data, topology, prim)
    bundle = load_bundle(model) if model else None
    table = run_bench(seq, bundle, test_fraction=test_fraction, output_prefix=output, quick=quick,
                      title=seq.name or data[0], progress=lambda line: click.echo(f"  {line}", err=True),
                      frames_per_topology=frames_per_topology, curves=not fixed_table)
    click.echo(table)
    click.echo(f"wrote {output}.md, {output}.png and {output}.json")
