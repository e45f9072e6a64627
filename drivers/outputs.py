"""Files a command writes: never overwrite without ``--force``, never write over an input,
and never leave a half-written file under the final name.

Every command writes ``NAME`` as ``NAME.partial`` (a live recording) or a hidden temporary
beside it (a table, a folder) and renames it to ``NAME`` once complete. The rename is a
no-clobber link when overwriting is not allowed, so a file that appeared meanwhile is not
replaced either. Used by record, demo, respond, analyze and the agent's ``--journal``/``--rrd``.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from drivers.errors import SiloquakeError

PARTIAL_SUFFIX = ".partial"


class OutputError(SiloquakeError, ValueError):
    """An output the command must not write (exists, is an input, cannot be created)."""


def partial_path(path: str | os.PathLike) -> str:
    """Where a live writer writes ``path`` until it is complete: ``run.mcap.partial``."""
    return os.fspath(path) + PARTIAL_SUFFIX


def _same(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return a.resolve() == b.resolve()


def check_output(
    path: str | os.PathLike,
    *,
    force: bool = False,
    inputs: Iterable[str | os.PathLike] = (),
    option: str = "output",
    partial: bool = False,
) -> Path:
    """Refuse an output that is an input, that exists (unless ``force``), whose folder is
    missing, or (``partial``) whose ``.partial`` is there (a killed run's only copy: never
    replaced, even with ``force``). Returns the path; raises :class:`OutputError`."""
    out = Path(path)
    for src in inputs:
        if _same(out, Path(src)):
            raise OutputError(f"{option} {out} is also an input: choose another file")
    if out.is_dir():
        raise OutputError(f"{option} {out} is a folder")
    if out.exists() and not force:
        raise OutputError(f"{option} {out} exists: choose another name or pass --force")
    if partial and os.path.exists(partial_path(out)):
        raise OutputError(
            f"{partial_path(out)} exists (a recording that did not stop cleanly?): "
            f"`siloquake repair {partial_path(out)} -o FIXED.mcap` recovers it; move it away first"
        )
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise OutputError(f"cannot create {option} {out}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise OutputError(f"cannot create {option} {out}: folder {parent} is not writable")
    return out


def commit(tmp: str | os.PathLike, final: str | os.PathLike, force: bool = False) -> None:
    """Rename a completed ``tmp`` to ``final``: atomically replacing it with ``force``, else
    only if ``final`` does not exist (``FileExistsError`` otherwise; ``tmp`` is kept)."""
    if force:
        os.replace(tmp, final)
        return
    os.link(tmp, final)  # fails if final exists: never clobbers
    os.unlink(tmp)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, force: bool = False) -> Iterator[str]:
    """Yield a temporary name beside ``path``; on success rename it to ``path``, on error
    remove it (``path`` is untouched either way)."""
    final = Path(path)
    tmp = str(final.with_name(f".{final.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"))
    os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))  # umask applies
    try:
        yield tmp
        commit(tmp, final, force)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def check_output_dir(
    path: str | os.PathLike, *, force: bool = False, option: str = "output"
) -> Path:
    """Refuse an existing non-empty folder unless ``force``, and a path that is a file (missing
    parent folders are made, as ``mkdir -p`` would)."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{option} {out} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise OutputError(f"{option} {out} is not empty: choose another folder or pass --force")
    return out


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, force: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; on success it becomes ``path`` (an earlier
    ``path`` is removed only then, and only with ``force``); on error it is removed."""
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
    umask = os.umask(0o022)  # read it (mkdtemp makes 0700; the folder is the user's output)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)
    try:
        yield tmp
        if final.is_dir():
            if any(final.iterdir()) and not force:
                raise OutputError(f"{final} was filled while writing; the results are in {tmp}")
            old = final.with_name(f".{final.name}.old-{os.getpid()}")
            final.rename(old)
            tmp.rename(final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(final)
    except OutputError:
        raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
