"""Answers kept on disk as small JSON files, one per (owner id, key): the narrative cache and the
judge-answer cache are this with their own fields.

An entry is written atomically as its answer arrives (an interrupted run resumes where it
stopped) and names its owner; one that is unreadable, of another owner or fails the subclass's
check is removed and asked again. A cache that cannot be written (a full or read-only disk) is a
warning, once, and the run goes on with the answer in memory.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

from spom.atomic import atomic_write_json
from spom.errors import SpomError
from spom.runlog import log


class JsonCache:
    owner = "owner"  # the entry's field naming whose answer it is ("narrator", "judge")
    name = "answer cache"  # in messages
    lost = "answers are asked again next time"  # what the warning says a failed write costs

    def __init__(self, root):
        self.root = Path(root)
        self._warned = False

    @staticmethod
    def key(*parts: str) -> str:
        h = hashlib.sha256()
        for part in parts:
            h.update(part.encode())
            h.update(b"\0")
        return h.hexdigest()

    def valid(self, entry: dict) -> bool:
        """Whether an entry read back holds an answer (the subclass's fields)."""
        return True

    def _path(self, owner_id: str, key: str) -> Path:
        oid = hashlib.sha256(owner_id.encode()).hexdigest()[:16]
        return self.root / oid / key[:2] / f"{key}.json"

    def get(self, owner_id: str, key: str) -> dict | None:
        """The entry, or None when absent (or unreadable: then removed)."""
        path = self._path(owner_id, key)
        if not path.exists():
            return None
        try:
            entry = json.loads(path.read_text())
            ok = isinstance(entry, dict) and entry.get(self.owner) == owner_id and self.valid(entry)
        except (OSError, UnicodeDecodeError, ValueError, RecursionError):  # a folder too: IsADirectoryError
            ok = False
        if not ok:
            try:
                if path.is_dir():
                    shutil.rmtree(path)
                else:
                    path.unlink(missing_ok=True)
            except OSError:  # a read-only cache: asked again all the same
                pass
            return None
        return entry

    def put(self, owner_id: str, key: str, entry: dict) -> None:
        try:
            atomic_write_json(self._path(owner_id, key), {self.owner: owner_id, **entry})
        except (OSError, SpomError) as e:  # SpomError: a full or read-only disk (spom.atomic)
            if not self._warned:
                log.warning(f"warning: {self.name} {self.root} cannot be written ({e}); going on "
                            f"without caching, so {self.lost}")
                self._warned = True
