"""Dataset card: what a success-prediction dataset holds, as counts and language statistics.

Language statistics are computed as for SP-RT-1 in the paper (vocabulary 49 words, 78,790 words,
mean sentence length 5.66): lower-cased whitespace tokens of every episode's instruction.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from spom.atomic import atomic_write_json
from spom.data.layout import Dataset, read_dataset

CARD_NAME = "card.json"


def _label_name(label: bool | None) -> str:
    return {True: "succeeded", False: "failed", None: "unlabelled"}[label]


def _sorted_counts(values) -> dict:
    return dict(sorted(Counter(values).items()))


def _name(value) -> str:
    """A task or failure mode as counted: itself when a string (as spom writes them), else its
    JSON text (an info.json written elsewhere may hold a number, a list, ... there)."""
    return value if isinstance(value, str) else json.dumps(value, sort_keys=True, ensure_ascii=False)


def dataset_card(dataset_or_episodes) -> dict:
    """Counts per split, label, task and failure mode, and language statistics, for a Dataset
    (from spom.data.read_dataset) or a list of Episodes."""
    if isinstance(dataset_or_episodes, Dataset):
        episodes = dataset_or_episodes.all_episodes()
    else:
        episodes = list(dataset_or_episodes)
    tokens = [ep.instruction.lower().split() for ep in episodes]
    words = sum(len(t) for t in tokens)
    by_split: dict[str, Counter] = {}
    for ep in episodes:
        by_split.setdefault(ep.split or "none", Counter())[_label_name(ep.label)] += 1
    card = {
        "episodes": len(episodes),
        "labels": _sorted_counts(_label_name(ep.label) for ep in episodes),
        "splits": {s: {"episodes": sum(c.values()), **dict(sorted(c.items()))}
                   for s, c in by_split.items()},
        "tasks": _sorted_counts(_name(ep.task) for ep in episodes if ep.task is not None),
        "failure_modes": _sorted_counts(_name(ep.failure_mode) for ep in episodes
                                        if ep.failure_mode is not None),
        "language": {
            "vocabulary_size": len({w for t in tokens for w in t}),
            "total_words": words,
            "mean_sentence_length": round(words / len(episodes), 4) if episodes else 0.0,
            "distinct_instructions": len({" ".join(t) for t in tokens}),
        },
    }
    if isinstance(dataset_or_episodes, Dataset):
        card["malformed_episodes"] = len(dataset_or_episodes.problems)
    return card


def write_card(root, extra: dict | None = None) -> dict:
    """Write <root>/card.json: `extra` (build options, held-out tasks, ...) then the statistics
    of the dataset read from `root`. Returns the card."""
    card = {**(extra or {}), **dataset_card(read_dataset(root))}
    atomic_write_json(Path(root) / CARD_NAME, card)
    return card
