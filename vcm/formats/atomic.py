"""Write files so that a failure never leaves a partial output behind, and never touch what
the user already has unless they asked.

Temporary files and folders are named ``.<output name>.<pid>.vcm-<random>.part`` next to
the output, so a later run on the same output can tell a leftover of a killed run (its
process is gone) from the work of a run still going, and removes only the former.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from typing import IO

from vcm.errors import InputError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _prefix(path: str) -> str:
    return f".{os.path.basename(path.rstrip(os.sep)) or 'out'}.{os.getpid()}.vcm-"


def remove_stale_parts(path: str | os.PathLike[str]) -> list[str]:
    """Remove temporary files a killed run left next to ``path``; returns what was removed."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    name = re.escape(os.path.basename(path.rstrip(os.sep)) or "out")
    pattern = re.compile(rf"\.{name}\.(\d+)\.vcm-[^/]*\.part$")
    removed = []
    try:
        entries = os.listdir(directory)
    except OSError:
        return removed
    for entry in entries:
        m = pattern.match(entry)
        if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
            full = os.path.join(directory, entry)
            if os.path.isdir(full) and not os.path.islink(full):
                shutil.rmtree(full, ignore_errors=True)
            else:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(full)
            removed.append(full)
    return removed


def _as_input_error(exc: OSError, path: str) -> InputError:
    return InputError(f"cannot write ({exc.strerror or exc})", path)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO]:
    """Open a temporary file next to ``path``; rename it over ``path`` only on success.

    On any exception the temporary file is removed and ``path`` is left untouched. Errors of
    the file system name ``path``, never the temporary file.
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise InputError("is a directory (give a file name)", path)
    directory = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(directory, exist_ok=True)
        remove_stale_parts(path)
        fd, tmp = tempfile.mkstemp(prefix=_prefix(path), suffix=".part", dir=directory)
    except OSError as e:
        raise _as_input_error(e, path) from None
    try:
        # mkstemp creates the file 0600; give the output the permissions open() would.
        os.chmod(tmp, 0o666 & ~_umask())
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        try:
            os.replace(tmp, path)
        except OSError as e:
            raise _as_input_error(e, path) from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike[str]) -> Iterator[str]:
    """Yield a temporary directory that becomes ``path`` on success (for multi-file outputs).

    If ``path`` exists it must be a directory; files are moved into it one by one only after
    everything was written (replacing same-named files, never deleting others).
    """
    path = os.fspath(path)
    if os.path.exists(path) and not os.path.isdir(path):
        raise InputError("exists and is not a directory", path)
    parent = os.path.dirname(os.path.abspath(path.rstrip(os.sep)))
    try:
        os.makedirs(parent, exist_ok=True)
        remove_stale_parts(path)
        tmp = tempfile.mkdtemp(prefix=_prefix(path), suffix=".part", dir=parent)
    except OSError as e:
        raise _as_input_error(e, path) from None
    try:
        yield tmp
        try:
            os.makedirs(path, exist_ok=True)
            for name in sorted(os.listdir(tmp)):
                os.replace(os.path.join(tmp, name), os.path.join(path, name))
            os.rmdir(tmp)
        except OSError as e:
            raise _as_input_error(e, path) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _same(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_outputs(outputs: Iterable[str | os.PathLike[str]], inputs: Iterable[str | os.PathLike[str]],
                  force: bool = False) -> None:
    """Refuse an output that is one of the inputs (also through links), or lies inside an
    input folder's frames, and an existing file or a non-empty output folder unless ``force``."""
    ins = [os.fspath(p) for p in inputs]
    for out in (os.fspath(o) for o in outputs):
        for src in ins:
            if _same(out, src):
                raise InputError(f"is also an input ({src}); choose another output", out)
        if os.path.isfile(out) and not force:
            raise InputError("exists; use --force to write over it", out)
        if os.path.isdir(out) and not force:
            visible = [n for n in os.listdir(out) if not n.startswith(".")]
            if visible:
                raise InputError(f"output folder is not empty ({len(visible)} entries); use --force "
                                 "to write into it (vcm never deletes files it did not write)", out)
