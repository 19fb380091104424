"""Judge answers on disk, as the narrative cache keeps narratives (spom.narration.cache): one
JSON file per (judge id, the conversation: every text and every image's content hash, in order),
written atomically as each answer arrives, so an interrupted run resumes and a rerun asks
nothing. The conversation holds the prompt, the style and the few-shot examples, so any change
in them is another key. Reading, writing and failures: spom.jsoncache.

Only answers are kept (refusals and unparseable texts included: they are the model's answer);
a call that failed is not, so a rerun asks it again. The cache lives in the feature cache
folder, under `judgements/`.
"""

from __future__ import annotations

from pathlib import Path

from spom.jsoncache import JsonCache


def judgement_cache_dir(feature_cache_root) -> Path:
    return Path(feature_cache_root) / "judgements"


class JudgementCache(JsonCache):
    """{"text", "refused", "logprobs"} per (judge id, the conversation's parts)."""

    owner = "judge"
    name = "judgement cache"
    lost = "episodes are judged again next time"

    @staticmethod
    def key(judge_id: str, parts: list[str]) -> str:
        return JsonCache.key(judge_id, *parts)

    def valid(self, entry: dict) -> bool:
        return (isinstance(entry.get("text"), str) and isinstance(entry.get("refused"), bool)
                and isinstance(entry.get("logprobs"), (list, type(None))))
