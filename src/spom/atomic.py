"""Atomic file writes: temp file in the same folder, then rename. Readers never see half a file."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path


def atomic_write_bytes(path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, ensure_ascii=False) + "\n").encode())


def replace_dir(tmp, final) -> None:
    """Put a finished folder, written under a temp name beside it, in place of `final`."""
    final = Path(final)
    if final.exists():
        shutil.rmtree(final)
    Path(tmp).rename(final)


def copy_dir(src, dst) -> None:
    """Copy a folder into place whole: copied beside `dst` under a temp name, then renamed."""
    dst = Path(dst)
    tmp = dst.with_name(f".{dst.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(src, tmp)
    replace_dir(tmp, dst)
