"""Where spom keeps things by default."""

from __future__ import annotations

import os
from pathlib import Path


def default_cache_dir() -> Path:
    """Frozen-feature cache: $SPOM_CACHE, else $XDG_CACHE_HOME/spom/features (~/.cache/...)."""
    if os.environ.get("SPOM_CACHE"):
        return Path(os.environ["SPOM_CACHE"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "spom" / "features"
