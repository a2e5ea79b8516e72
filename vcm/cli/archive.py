"""``vcm archive``: batch archival of many caches (vcm.archive does the work)."""

from __future__ import annotations

import os
import sys

import click

from vcm.cli._common import CONTEXT, EXIT_USER_ERROR, fmt_bytes, user_errors

#: ``--model-kind`` values, spelled out so that ``vcm --help`` imports no codec
#: (vcm.model_choice.MODEL_KINDS; a test keeps the two equal).
MODEL_KINDS = ("auto", "none", "pca", "ae")


@click.command(context_settings=CONTEXT)
@click.argument("sources", nargs=-1, required=True)
@click.option("-o", "--output", required=True, metavar="ARCHIVE/",
              help="Archive directory (created; a rerun adds what is missing).")
@click.option("--max-error", type=float, metavar="E",
              help="Bound on every decoded coordinate, in data units (same for every cache).")
@click.option("--max-error-percent", type=float, default=0.1, show_default=True, metavar="P",
              help="Without --max-error: bound each cache by P % of its bounding-box diagonal.")
@click.option("--lossless", is_flag=True,
              help="Bit-exact float32 streams instead of an error bound (no --max-error).")
@click.option("-m", "--model", "models", multiple=True, metavar="MODEL.vcmm",
              help="Use this model for caches of its topology (repeatable); the other "
                   "topologies get what --model-kind picks.")
@click.option("--model-kind", type=click.Choice(MODEL_KINDS), default="auto", show_default=True,
              help="auto: per topology, store a model (PCA or an autoencoder) only where the "
                   "estimated total of streams + model is smaller than streams without one; "
                   "none / pca / ae: that kind for every topology.")
@click.option("--threads", type=click.IntRange(min=1), metavar="N",
              help="Codec threads per cache (default: all usable cores).")
@click.option("--time-budget", type=float, metavar="SECONDS",
              help="Most training seconds for an autoencoder (default: 60 s per million "
                   "vertex-frames that will use it, 20-480 s).")
@click.option("--config", "config_path", metavar="ARCH.json",
              help="Autoencoder architecture for training.")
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
@user_errors
def archive(sources: tuple[str, ...], output: str, max_error: float | None,
            max_error_percent: float, lossless: bool, models: tuple[str, ...], model_kind: str,
            threads: int | None, time_budget: float | None,
            config_path: str | None, topology: str | None, embed_model: bool,
            keep_encoders: bool, epochs: int | None, scheduler: str | None,
            workers: int | None) -> None:
    """Archive many caches: one verified stream per cache, a model per topology only where it pays.

    Each SOURCE is one sequence (a cache file, an archive of frames or a directory of
    frames). Caches are grouped by topology. Per topology (unless -m gives its model) the
    largest cache is coded without a model, as `vcm compress --model-kind none` would; from
    it the archive estimates the total bytes of all that topology's caches with no model,
    with a PCA basis and with an autoencoder's compact decoder (each model counted once),
    fits a model only where its bytes could pay, trains an autoencoder only where its decoder
    could (its budget scaled to the frames that will use it), and keeps the smallest. The
    choice and the estimates are printed and recorded in ARCHIVE/manifest.json; with no model
    the streams are the ones `vcm compress` writes. Every stream is error-bounded, decoded
    again and compared with its source before it is recorded in the manifest, so a cache is
    either archived within the bound or reported as failed; sources are never modified.
    Rerunning skips caches whose source and stream are unchanged and reuses models a run
    that died had trained. Exit status 2 when any cache failed (the others are archived;
    failures are also listed in the manifest).

    One run at a time works on an archive: a second run on the same ARCHIVE/ waits until
    the first has finished (it says so), then does what is still missing.

    With --workers N or --scheduler, the model choice (one task per new topology) and
    compression (one task per cache) run on Dask workers; this process alone writes the
    manifest.

    \b
    Examples:
      vcm archive sims/*.npz -o archive/
      vcm archive shots/*/ -o archive/ --max-error 0.001 --model-kind none
      vcm archive sims/*.npz -o archive/ --workers 4
      vcm archive sims/*.npz -o /shared/archive/ --scheduler tcp://head:8786
      vcm decompress archive/shot_010.vcm -m archive/models/ -o shot_010/
    """
    from vcm.archive import archive as run_archive

    try:
        result = run_archive(list(sources), output, topology=topology, models=list(models),
                             max_error=max_error, max_error_percent=max_error_percent,
                             model_kind=model_kind, threads=threads, lossless=lossless,
                             time_budget=time_budget, epochs=epochs, config=config_path,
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
            click.echo(f"{e.name:<{width}}  {e.frames:>6}  {fmt_bytes(e.source_bytes):>10}  "
                       f"{fmt_bytes(e.stream_bytes):>10}  {ratio:>6.1f}x  {e.max_error:>10.4g}  "
                       f"{e.max_error_bound:>10.4g}")
    for topo, row in sorted(result.choices.items()):
        click.echo(f"topology {topo[:12]}: {row['kind']}"
                   + (f" ({row['summary']})" if row.get("summary") else ""))
    t = result.totals()
    click.echo(f"{len(result.written)} archived, {len(result.skipped)} unchanged, "
               f"{len(result.failed)} failed; {len(result.trained)} model(s) trained, "
               f"{len(set(result.models.values()))} used; sources "
               f"{fmt_bytes(t['source_bytes'])} -> streams {fmt_bytes(t['stream_bytes'])} + "
               f"models {fmt_bytes(t['model_bytes'])} ({t['ratio']:.1f}x)")
    for src, msg in result.failed:
        named = os.path.basename(src.rstrip("/")) in msg
        click.echo(f"vcm: failed: {msg if named else f'{src}: {msg}'}", err=True)
    if result.failed:
        sys.exit(EXIT_USER_ERROR)
