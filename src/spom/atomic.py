"""Atomic file writes: temp file in the same folder, then rename. Readers never see half a file.

Durable too: the file is fsynced before the rename and its folder after, so a power cut leaves
the old file or the new one, never an empty one in its place (caches, which check what they
read, skip it). A full, over-quota or read-only disk is a one-line SpomError naming what was
being written, and no temp file stays behind; one that a killed writer left (its pid is in the
name) is removed by the next write of that file.
"""

from __future__ import annotations

import errno
import functools
import json
import math
import os
import re
import shutil
import tempfile
from contextlib import contextmanager, suppress
from pathlib import Path

from spom.errors import SpomError


# What the user is told for the disk errors they can fix (free space, a quota, a writable folder).
_DISK_ERRORS = {getattr(errno, name): text for name, text in (
    ("ENOSPC", "no space left on device"), ("EDQUOT", "disk quota exceeded"), ("EROFS", "read-only file system"),
    ("EFBIG", "file too large for this file system"), ("EACCES", "permission denied")) if hasattr(errno, name)}


@contextmanager
def writing(path):
    """Around the writes of `path`: a disk error (full, over quota, read-only, not writable)
    becomes a one-line SpomError "no space left on device writing PATH"."""
    try:
        yield
    except OSError as e:
        if e.errno not in _DISK_ERRORS:
            raise
        raise SpomError(f"{_DISK_ERRORS[e.errno]} writing {path}") from None


def atomic_write_bytes(path, data: bytes, durable: bool = True) -> None:
    """durable=False: no fsync, for files whose reader detects a torn one (a cache entry)."""
    path = Path(path)
    with writing(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        _remove_orphans(path)
        # the writer's pid in the name: a temp file left by a killed writer is known as such
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp")
        try:
            if hasattr(os, "fchmod"):  # mkstemp makes it 0600: give it the mode open() would
                os.fchmod(fd, 0o666 & ~_umask())
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                if durable:
                    f.flush()
                    os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            with suppress(OSError):
                os.unlink(tmp)
            raise
        if durable:
            _fsync(path.parent)


@functools.cache
def _umask() -> int:
    """The process's umask, read once (the only portable way sets it and puts it back)."""
    mask = os.umask(0o22)
    os.umask(mask)
    return mask


def _remove_orphans(path: Path) -> None:
    """Delete the temp files of `path` whose writer no longer runs (killed before its rename);
    another process's write in progress is left alone. POSIX only (os.kill(pid, 0) probes)."""
    if os.name != "posix":
        return
    prefix = f".{path.name}."  # then "<pid>.<mkstemp's random part>.tmp"
    with suppress(OSError), os.scandir(path.parent) as entries:
        for entry in entries:
            if not (entry.name.startswith(prefix) and entry.name.endswith(".tmp")):
                continue
            m = _TEMP_TAIL.fullmatch(entry.name, len(prefix))
            if m and not _running(int(m.group(1))):
                with suppress(OSError):
                    os.unlink(entry.path)


# compiled once: a pattern made per file (re.escape of its name) misses re's cache, and cost
# 0.7 ms a write, 9 s of a demo's 12,703 feature-cache writes
_TEMP_TAIL = re.compile(r"(\d+)\.[a-z0-9_]+\.tmp")


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # (EPERM: another user's process)
        pass
    return True


def atomic_write_json(path, obj) -> None:
    atomic_write_bytes(path, json_text(obj, path).encode())


def json_text(obj, path) -> str:
    """obj as strict JSON: NaN and infinity are not JSON (other readers refuse them), so a
    SpomError naming `path` and where the number is, before anything is written."""
    try:
        return json.dumps(obj, indent=1, ensure_ascii=False, allow_nan=False) + "\n"
    except ValueError:
        where = _nonfinite(obj)
        if where is None:
            raise
        raise SpomError(f"{path}: not written, it would hold a non-finite number at {where or 'the top'}") from None


def _nonfinite(obj, at: str = "") -> str | None:
    """Where in obj a NaN or infinity is ("metrics.auroc", "history[3].loss"), or None."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else at
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, (list, tuple)) else ()
    for k, v in items:
        found = _nonfinite(v, f"{at}[{k}]" if isinstance(k, int) else f"{at}.{k}" if at else str(k))
        if found is not None:
            return found
    return None


def replace_dir(tmp, final) -> None:
    """Put a finished folder, written under a temp name beside it, in place of `final`. The old
    one is renamed aside (`.NAME.old`) and deleted last, so at every moment one of them is whole
    on disk; a folder left aside by a crash is never read as `final`, and the next call here
    deletes it."""
    tmp, final = Path(tmp), Path(final)
    with writing(final):
        for folder, _, names in os.walk(tmp):  # its files on disk before the rename can be
            for name in names:
                if not os.path.islink(Path(folder) / name):  # a linked image is the source's file
                    _fsync(Path(folder) / name)
            _fsync(folder)
        aside = final.with_name(f".{final.name}.old")
        if aside.exists():
            shutil.rmtree(aside)
        had_old = final.exists()
        if had_old:
            final.rename(aside)
        try:
            tmp.rename(final)
        except BaseException:
            if had_old:
                aside.rename(final)
            raise
        _fsync(final.parent)
        if had_old:
            shutil.rmtree(aside)


def _fsync(path) -> None:
    """A file's data, or a folder's entries (a rename), on disk."""
    if os.name != "posix" and Path(path).is_dir():  # Windows cannot open a folder
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as e:
        if e.errno not in (errno.EINVAL, errno.ENOTSUP):  # a file system without fsync of folders
            raise
    finally:
        os.close(fd)


def copy_dir(src, dst) -> None:
    """Copy a folder into place whole: copied beside `dst` under a temp name, then renamed."""
    dst = Path(dst)
    tmp = dst.with_name(f".{dst.name}.tmp")
    try:
        with writing(dst):
            if tmp.exists():
                shutil.rmtree(tmp)
            # not shutil.copytree: it gathers errors into one without an errno (a full disk unnamed)
            for folder, _, names in os.walk(src):
                here = tmp / Path(folder).relative_to(src)
                here.mkdir()
                for name in names:
                    shutil.copy2(Path(folder) / name, here / name)
            replace_dir(tmp, dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
