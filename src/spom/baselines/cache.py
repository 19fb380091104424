"""Judge answers on disk, as the narrative cache keeps narratives (spom.narration.cache): one
JSON file per (judge id, the conversation: every text and every image's content hash, in order),
written atomically as each answer arrives, so an interrupted run resumes and a rerun asks
nothing. The conversation holds the prompt, the style and the few-shot examples, so any change
in them is another key. An unreadable entry is removed and asked again; an entry that cannot be
written is a warning, once, and the run goes on.

Only answers are kept (refusals and unparseable texts included: they are the model's answer);
a call that failed is not, so a rerun asks it again. The cache lives in the feature cache
folder, under `judgements/`.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

from spom.atomic import atomic_write_json
from spom.errors import SpomError
from spom.runlog import log


def judgement_cache_dir(feature_cache_root) -> Path:
    return Path(feature_cache_root) / "judgements"


class JudgementCache:
    def __init__(self, root):
        self.root = Path(root)
        self._warned = False

    @staticmethod
    def key(judge_id: str, parts: list[str]) -> str:
        h = hashlib.sha256()
        for part in (judge_id, *parts):
            h.update(part.encode())
            h.update(b"\0")
        return h.hexdigest()

    def _path(self, judge_id: str, key: str) -> Path:
        jid = hashlib.sha256(judge_id.encode()).hexdigest()[:16]
        return self.root / jid / key[:2] / f"{key}.json"

    def get(self, judge_id: str, key: str) -> dict | None:
        """{"text", "refused", "logprobs"}, or None when absent (or unreadable: then removed)."""
        path = self._path(judge_id, key)
        if not path.exists():
            return None
        try:
            entry = json.loads(path.read_text())
            ok = (entry.get("judge") == judge_id and isinstance(entry.get("text"), str)
                  and isinstance(entry.get("refused"), bool) and isinstance(entry.get("logprobs"), (list, type(None))))
        except (OSError, UnicodeDecodeError, ValueError, AttributeError):  # a folder too: IsADirectoryError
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

    def put(self, judge_id: str, key: str, entry: dict) -> None:
        try:
            atomic_write_json(self._path(judge_id, key), {"judge": judge_id, **entry})
        except (OSError, SpomError) as e:  # SpomError: a full or read-only disk (spom.atomic)
            if not self._warned:
                log.warning(f"warning: judgement cache {self.root} cannot be written ({e}); going on without "
                            "caching, so episodes are judged again next time")
                self._warned = True
