"""``vcm archive``: batch archival of many caches (vcm.archive does the work)."""

from __future__ import annotations

import os
import sys

import click

from vcm.cli._common import CONTEXT, EXIT_USER_ERROR, fmt_bytes, user_errors


@click.command(context_settings=CONTEXT)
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
@user_errors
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
            click.echo(f"{e.name:<{width}}  {e.frames:>6}  {fmt_bytes(e.source_bytes):>10}  "
                       f"{fmt_bytes(e.stream_bytes):>10}  {ratio:>6.1f}x  {e.max_error:>10.4g}  "
                       f"{e.max_error_bound:>10.4g}")
    t = result.totals()
    click.echo(f"{len(result.written)} archived, {len(result.skipped)} unchanged, "
               f"{len(result.failed)} failed; {len(result.trained)} model(s) trained; sources "
               f"{fmt_bytes(t['source_bytes'])} -> streams {fmt_bytes(t['stream_bytes'])} + "
               f"models {fmt_bytes(t['model_bytes'])} ({t['ratio']:.1f}x)")
    for src, msg in result.failed:
        named = os.path.basename(src.rstrip("/")) in msg
        click.echo(f"vcm: failed: {msg if named else f'{src}: {msg}'}", err=True)
    if result.failed:
        sys.exit(EXIT_USER_ERROR)
