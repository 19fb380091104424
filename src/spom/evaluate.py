"""Evaluation of a model on labelled episodes: the report (metrics.py) with per-task and
per-failure-mode accuracy, and predictions for unlabelled data."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spom.atomic import atomic_write_json
from spom.data.episode import Episode
from spom.metrics import classification_report, write_report


def episode_report(episodes: list[Episode], probs: np.ndarray, threshold: float, extra: dict | None = None) -> dict:
    report = classification_report([e.label for e in episodes], probs, threshold,
                                   tasks=[e.task for e in episodes],
                                   failure_modes=[e.failure_mode for e in episodes])
    return {**report, **(extra or {})}


def swap_accuracy(report: dict) -> float | None:
    swap = report["per_failure_mode"].get("instruction_swap")
    return None if swap is None else swap["accuracy"]


def save_report(report: dict, path, episodes: list[Episode], probs: np.ndarray) -> list[Path]:
    return write_report(report, path, [e.label for e in episodes], probs)


def save_predictions(path, episodes: list[Episode], probs: np.ndarray, threshold: float, extra: dict) -> None:
    rows = [{"episode": e.id, "instruction": e.instruction, "p_success": float(p),
             "success": bool(p >= threshold), "label": e.label} for e, p in zip(episodes, probs)]
    atomic_write_json(path, {**extra, "n": len(rows), "threshold": threshold, "predictions": rows})
