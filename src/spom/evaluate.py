"""Evaluation of a model on labelled episodes: the report (metrics.py) with per-task and
per-failure-mode accuracy, and predictions for unlabelled data."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spom.atomic import atomic_write_json
from spom.data.episode import Episode
from spom.metrics import classification_report, write_report
from spom.operating import STANDARD, realised_table
from spom.train import predict_logits, probs_from_logits, swap_candidates


def episode_report(episodes: list[Episode], probs: np.ndarray, threshold: float, extra: dict | None = None) -> dict:
    def recorded(field):  # where the dataset records them: cameras (SP-MW), platforms (spom data mix)
        names = [e.extra.get(field) for e in episodes]
        return names if any(n is not None for n in names) else None

    report = classification_report([e.label for e in episodes], probs, threshold,
                                   tasks=[e.task for e in episodes],
                                   failure_modes=[e.failure_mode for e in episodes],
                                   cameras=recorded("camera"), platforms=recorded("platform"))
    return {**report, **(extra or {})}


def swap_accuracy(report: dict) -> float | None:
    swap = report["per_failure_mode"].get("instruction_swap")
    return None if swap is None else swap["accuracy"]


def instruction_sensitivity(model, table, tasks: list, temperature: float, threshold: float,
                            precision: str = "fp32") -> dict:
    """How much the model's answer depends on the instruction (sensitivity_of, scored by the
    calibrated model)."""
    def score(rows, instr):
        return probs_from_logits(predict_logits(model, table, precision=precision, rows=rows, instr=instr),
                                 temperature)

    return sensitivity_of(score, table, tasks, threshold)


def sensitivity_of(score, table, tasks: list, threshold: float) -> dict:
    """Each successful episode asked again with the nearest instruction (in the language space)
    that is not one of its own task's, so its antonym where the split has one, built on the fly
    (the data is not relabelled). score(rows, instr) → P(success) of those rows with those
    instruction indices (instr None: their own). mean_drop: mean P(success | own) −
    P(success | swapped); flip_rate: share of those successes answered failure once swapped. A
    model that ignores the instruction scores 0."""
    import torch

    if table.labels is None:
        return {"n": 0, "mean_drop": None, "flip_rate": None, "reason": "no labels"}
    candidates = swap_candidates(table, tasks, k=1)
    rows = [i for i in range(len(table)) if int(table.labels[i]) == 1 and candidates[i]]
    if not rows:
        return {"n": 0, "mean_drop": None, "flip_rate": None,
                "reason": "no successful episode has an instruction of another task to swap in"}
    rows_t = torch.tensor(rows)
    own = score(rows_t, None)
    swapped = score(rows_t, torch.tensor([candidates[i][0] for i in rows]))
    return {"n": len(rows), "mean_drop": float(np.mean(own - swapped)),
            "flip_rate": float(np.mean(swapped < threshold)), "threshold": threshold,
            "swap": "nearest other-task instruction in language space (antonyms first)"}


def describe_sensitivity(s: dict) -> str:
    """One line on instruction sensitivity, for the console."""
    if not s["n"]:
        return f"instruction sensitivity: n/a ({s['reason']})"
    return (f"instruction sensitivity: P(success) drops by {s['mean_drop']:.3f} on average when a success's "
            f"instruction is swapped for another task's; {s['flip_rate']:.1%} flip to failure (n {s['n']})")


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
