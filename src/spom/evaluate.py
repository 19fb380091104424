"""Evaluation of a model on labelled episodes: the report (metrics.py) with per-task and
per-failure-mode accuracy, and predictions for unlabelled data."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spom.atomic import atomic_write_json
from spom.data.episode import Episode
from spom.metrics import classification_report, write_report
from spom.operating import STANDARD, realised_table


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


def operating_points_report(predictor, episodes: list[Episode], probs: np.ndarray) -> dict:
    """The predictor's operating point and the standard ones, each chosen on the checkpoint's
    validation scores, with what they realise on these episodes against their targets."""
    v = predictor.config.get("validation") or {}
    labels = [e.label for e in episodes]
    specs = dict.fromkeys([predictor.operating_point.name, *STANDARD])
    table = realised_table(specs, v.get("label"), v.get("p_success"), labels, probs)
    return {"operating_point": table[predictor.operating_point.name], "operating_points": table}


def save_predictions(path, episodes: list[Episode], probs: np.ndarray, predictor, extra: dict) -> None:
    point = predictor.operating_point
    rows = [{"episode": e.id, "instruction": e.instruction, "p_success": float(p), "success": d == "success",
             "decision": d, "label": e.label} for e, p, d in zip(episodes, probs, point.decide_many(probs))]
    atomic_write_json(path, {**extra, "n": len(rows), "threshold": predictor.threshold,
                             "operating_point": point.to_dict(), "predictions": rows})
