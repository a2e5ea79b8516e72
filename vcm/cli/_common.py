"""Helpers shared by the command modules: error printing, argument parsing, input reading."""

from __future__ import annotations

import functools
import os
import re
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from vcm.errors import InputError, VcmError

EXIT_USER_ERROR = 2
#: click settings of every command: -h as well as --help, wide help text.
CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


class Terminated(KeyboardInterrupt):
    """SIGTERM (a job scheduler, ``kill``) turned into an exception, so that the atomic writers'
    cleanup runs as on Ctrl-C: no temporary ``.part`` file is left behind."""


def _on_sigterm(signum: int, frame: Any) -> None:
    raise Terminated


def user_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Print user errors as one line and exit 2; keep tracebacks for real bugs."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, _on_sigterm)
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
        except KeyboardInterrupt as err:
            click.echo("vcm: " + ("terminated" if isinstance(err, Terminated) else "interrupted")
                       + "; no output was written", err=True)
            sys.exit(128 + signal.SIGTERM if isinstance(err, Terminated) else 130)

    return wrapper


_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_.-]*$")


def parse_landmarks(text: str | None, what: str) -> tuple[list[int] | None, dict[int, str]]:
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


def parse_range(text: str | None) -> tuple[int, int | None]:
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


#: Where a --prim given to a command that does not take it itself is kept (see vcm.cli.main).
PRIM_META = "vcm.prim"


def prim_option(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``--prim /PATH``: the USD mesh prim to read, passed to :func:`read_inputs`."""
    return click.option(
        "--prim", metavar="/PATH",
        help="USD input: the mesh prim to read (needed when the stage has several animated meshes).")(fn)


def show_progress() -> bool:
    """Progress bars only on a terminal: in a log or a pipe tqdm's carriage-return redraws
    are noise, and importing tqdm costs about 30 ms of a 0.3 s command (docs/bench/cli-speed.md)."""
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # stderr closed or replaced by something without a tty
        return False


def threads_option(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``--threads N``: coding threads (default every usable core); the output does not depend on it."""
    return click.option(
        "--threads", type=click.IntRange(min=1), metavar="N",
        help="Threads for coding (default: every usable core); the output is identical for any N.")(fn)


def read_inputs(paths: tuple[str, ...], topology: str | None, prim: str | None = None):
    """The sequence the command's input paths name (see :func:`vcm.formats.read_sequence`);
    ``prim`` defaults to a --prim the group gave the command (vcm.cli.main)."""
    from vcm.formats import read_sequence

    if prim is None:
        ctx = click.get_current_context(silent=True)
        prim = ctx.meta.get(PRIM_META) if ctx is not None else None
    return read_sequence(list(paths), topology=topology, prim=prim)


def fmt_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.2f} {unit}"
        n /= 1024
    return f"{n:.2f} GiB"


def load_bundle(model: str | None):
    """The bundle ``-m`` names (see :func:`vcm.pipeline.require_model`); an error without one."""
    from vcm.pipeline import require_model

    return require_model(model)


def load_frame(path: str, bundle: Any):
    """The first frame of a mesh file, checked against ``bundle``'s mesh."""
    from vcm.pipeline import read_frame

    return read_frame(path, bundle)


def write_frames(positions: Any, bundle: Any, output: str, fmt: str | None = None) -> None:
    """Write ``positions`` with ``bundle``'s mesh (see :func:`vcm.formats.write_sequence`)."""
    from vcm.formats import MeshSequence, write_sequence

    seq = MeshSequence.from_arrays(positions, bundle.topology, name=output)
    write_sequence(seq, output, fmt=fmt)
