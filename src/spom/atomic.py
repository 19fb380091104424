"""Atomic file writes: temp file in the same folder, then rename. Readers never see half a file."""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from pathlib import Path

from spom.errors import SpomError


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
    """Strict JSON: NaN and infinity are not JSON (other readers refuse them), so never written."""
    try:
        text = json.dumps(obj, indent=1, ensure_ascii=False, allow_nan=False)
    except ValueError:
        where = _nonfinite(obj)
        if where is None:
            raise
        raise SpomError(f"{path}: not written, it would hold a non-finite number at {where or 'the top'}") from None
    atomic_write_bytes(path, (text + "\n").encode())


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
