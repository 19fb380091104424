"""Evaluation metrics for success prediction, written with numpy (scipy for the exact McNemar test).

Positive class = success. A sample is predicted successful when P(success) >= threshold.

Edge cases (all chosen so that a report is always valid JSON, never NaN):
- precision with no predicted positives, recall with no actual positives, and F1 when
  precision + recall = 0 are 0.0;
- balanced accuracy averages the recall of the classes that are present (one class: its recall);
- AUROC is None (JSON null) when only one class is present; ties count 1/2 (Mann-Whitney U
  with average ranks);
- ECE uses equal-width bins on [0, 1] over the confidence of the *predicted* class
  (p if predicted success, else 1 - p): sum over bins of |accuracy - mean confidence| x bin fraction.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from spom.atomic import atomic_write_bytes, atomic_write_json
from spom.errors import SpomError

# Key for samples without a task, or failures without a failure mode.
UNKNOWN = "unknown"


def classification_report(
    labels,
    probs,
    threshold: float = 0.5,
    tasks=None,
    failure_modes=None,
    cameras=None,
    platforms=None,
    n_bins: int = 10,
    n_boot: int = 1000,
    seed: int = 0,
) -> dict:
    """All metrics for one set of predictions, as a JSON-ready dict.

    labels: bools (True = success); probs: P(success) in [0, 1]. tasks / failure_modes are
    optional per-sample names; without them per_task / per_failure_mode are {}; with cameras
    or platforms (per-sample names) per_camera / per_platform is added. In
    per_failure_mode a sample with failure mode None goes under "success" if it succeeded,
    else under "unknown". accuracy_ci95 is a seeded percentile bootstrap over samples.
    """
    y, p = _check(labels, probs)
    n = len(y)
    if not (isinstance(threshold, (int, float, np.number)) and 0.0 <= threshold <= 1.0):
        raise SpomError(f"threshold must be a number in [0, 1], got {threshold!r}")
    threshold = float(threshold)
    if not (isinstance(n_bins, int) and n_bins >= 1):
        raise SpomError(f"n_bins must be an integer >= 1, got {n_bins!r}")
    if not (isinstance(n_boot, int) and n_boot >= 1):
        raise SpomError(f"n_boot must be an integer >= 1, got {n_boot!r}")
    tasks = _check_names(tasks, n, "tasks")
    failure_modes = _check_names(failure_modes, n, "failure_modes")
    cameras = _check_names(cameras, n, "cameras")
    platforms = _check_names(platforms, n, "platforms")

    pred = p >= threshold
    correct = pred == y
    conf = _confusion(y, pred)
    tp, fp, tn, fn = conf["tp"], conf["fp"], conf["tn"], conf["fn"]
    precision = _ratio(tp, tp + fp)
    recall = _ratio(tp, tp + fn)
    f1 = _ratio(2 * precision * recall, precision + recall)
    # Balanced accuracy: mean recall over the classes that are present.
    class_recalls = ([recall] if tp + fn else []) + ([_ratio(tn, tn + fp)] if tn + fp else [])

    def per(names) -> dict:
        return {key: {"n": len(idx), "accuracy": float(correct[idx].mean()), "confusion": _confusion(y[idx], pred[idx])}
                for key, idx in _groups([UNKNOWN if t is None else str(t) for t in names])}

    per_task = per(tasks) if tasks is not None else {}
    per_mode = {}
    if failure_modes is not None:
        keys = [
            str(m) if m is not None else ("success" if ok else UNKNOWN)
            for m, ok in zip(failure_modes, y)
        ]
        for key, idx in _groups(keys):
            per_mode[key] = {"n": len(idx), "accuracy": float(correct[idx].mean())}

    return {
        "n": n,
        "threshold": threshold,
        "accuracy": float(correct.mean()),
        "balanced_accuracy": float(np.mean(class_recalls)),
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "auroc": auroc(y, p),
        "ece": ece(y, p, threshold, n_bins),
        "brier": float(np.mean((p - y) ** 2)),
        "confusion": conf,
        "per_task": per_task,
        "per_failure_mode": per_mode,
        **({"per_camera": per(cameras)} if cameras is not None else {}),
        **({"per_platform": per(platforms)} if platforms is not None else {}),
        "accuracy_ci95": _bootstrap_ci(correct, n_boot, seed),
    }


def auroc(labels, probs) -> float | None:
    """Area under the ROC curve = P(score of a success > score of a failure), ties count 1/2.

    None when only one class is present.
    """
    y, p = _check(labels, probs)
    n_pos = int(y.sum())
    n_neg = len(y) - n_pos
    if n_pos == 0 or n_neg == 0:
        return None
    # Average ranks (1-based) so that tied scores share their rank: Mann-Whitney U.
    _, inverse, counts = np.unique(p, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    ranks = ((ends - counts + 1 + ends) / 2)[inverse]
    u = ranks[y].sum() - n_pos * (n_pos + 1) / 2
    return float(u / (n_pos * n_neg))


def reliability_bins(labels, probs, threshold: float = 0.5, n_bins: int = 10) -> list[dict]:
    """Equal-width bins on [0, 1] over the predicted class's confidence.

    Bin i holds confidences in (lo, hi], the first bin also holds 0. Each bin:
    {"lo", "hi", "count", "accuracy", "confidence"}; accuracy / confidence are None when empty.
    """
    y, p = _check(labels, probs)
    pred = p >= threshold
    conf = np.where(pred, p, 1.0 - p)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    which = np.searchsorted(edges[1:-1], conf, side="left")
    bins = []
    for i in range(n_bins):
        in_bin = which == i
        count = int(in_bin.sum())
        bins.append({
            "lo": float(edges[i]),
            "hi": float(edges[i + 1]),
            "count": count,
            "accuracy": float((pred[in_bin] == y[in_bin]).mean()) if count else None,
            "confidence": float(conf[in_bin].mean()) if count else None,
        })
    return bins


def ece(labels, probs, threshold: float = 0.5, n_bins: int = 10) -> float:
    """Expected calibration error: sum over bins of |accuracy - mean confidence| x bin fraction.

    Bins are the equal-width bins of reliability_bins, over the predicted class's confidence.
    """
    bins = reliability_bins(labels, probs, threshold, n_bins)
    n = sum(b["count"] for b in bins)
    return float(sum(abs(b["accuracy"] - b["confidence"]) * b["count"] / n for b in bins if b["count"]))


def write_report(report: dict, path, labels=None, probs=None, n_bins: int = 10) -> list[Path]:
    """Write the report as JSON, plus <stem>_confusion.png and <stem>_reliability.png next to it.

    The confusion matrix comes from the report itself, so it is always drawn; the reliability
    diagram needs the labels and probs. Every file is written atomically. Returns the paths written.
    """
    path = Path(path)
    if (labels is None) != (probs is None):
        raise SpomError("write_report needs both labels and probs for the reliability diagram, or neither")
    bins = None
    if labels is not None:
        bins = reliability_bins(labels, probs, report["threshold"], n_bins)
        if sum(b["count"] for b in bins) != report["n"]:
            raise SpomError(f"write_report: {len(labels)} labels given for a report of n={report['n']} samples")

    atomic_write_json(path, report)
    written = [path]
    confusion_png = path.with_name(f"{path.stem}_confusion.png")
    _save_png(_confusion_figure(report["confusion"]), confusion_png)
    written.append(confusion_png)
    if bins is not None:
        reliability_png = path.with_name(f"{path.stem}_reliability.png")
        _save_png(_reliability_figure(bins, report["ece"]), reliability_png)
        written.append(reliability_png)
    return written


def mean_std(values) -> dict:
    """Summary of one metric over seeds; std is the sample std (ddof=1), 0.0 for a single value."""
    try:
        vals = [float(v) for v in values]
    except (TypeError, ValueError) as e:
        raise SpomError(f"mean_std needs numbers: {e}") from None
    if not vals:
        raise SpomError("mean_std needs at least one value")
    if not all(math.isfinite(v) for v in vals):
        raise SpomError(f"mean_std needs finite values, got {vals}")
    arr = np.array(vals)
    std = float(arr.std(ddof=1)) if len(arr) > 1 else 0.0
    return {"mean": float(arr.mean()), "std": std, "n": len(vals), "values": vals}


def mcnemar(correct_a, correct_b) -> dict:
    """Paired comparison of two models on the same samples: the discordant counts (a right and b
    wrong, the reverse) and the exact two-sided McNemar p-value (binomial test on the discordant
    pairs), the test that says whether a gap in accuracy is more than chance.

    The p-value is scipy's exact binomial test, `binomtest(only_a, n_discordant, 0.5)`: at p = 1/2
    it equals 2 * P(X <= min(only_a, only_b)) capped at 1, and 1.0 when no pair is discordant.
    """
    a = np.asarray(correct_a, dtype=bool)
    b = np.asarray(correct_b, dtype=bool)
    if a.shape != b.shape or a.ndim != 1:
        raise SpomError(f"mcnemar needs two equal-length 1-D arrays, got shapes {a.shape} and {b.shape}")
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(~a & b))
    n = only_a + only_b
    if n:
        from scipy.stats import binomtest  # here, so that importing spom.metrics stays cheap

        p = min(1.0, float(binomtest(only_a, n, 0.5).pvalue))
    else:
        p = 1.0
    return {"n": len(a), "only_a_correct": only_a, "only_b_correct": only_b, "p_value": p}


def seed_test(correct_a, correct_b) -> dict:
    """Welch's two-sided t-test of the per-seed accuracies of a against b (seeds × episodes
    booleans each): does the recipe differ, seed to seed? p_value None with fewer than two
    seeds a side, or when neither side varies (the test is undefined)."""
    acc_a = np.atleast_2d(np.asarray(correct_a, dtype=float)).mean(axis=1)
    acc_b = np.atleast_2d(np.asarray(correct_b, dtype=float)).mean(axis=1)
    p = None
    if min(len(acc_a), len(acc_b)) >= 2 and (acc_a.std() > 0 or acc_b.std() > 0):
        from scipy.stats import ttest_ind  # here, so that importing spom.metrics stays cheap

        p = float(ttest_ind(acc_a, acc_b, equal_var=False).pvalue)
    return {"a": acc_a.tolist(), "b": acc_b.tolist(), "difference": float(acc_a.mean() - acc_b.mean()),
            "welch_p_value": p}


def format_p(p: float | None) -> str:
    """A p-value as the reports print it; "–" where the test is undefined."""
    return "–" if p is None else f"{p:.2g}"


def format_paired(mcnemar_p: float, welch_p: float | None) -> str:
    """The two tests of a paired comparison as `spom compare` and the demo print them: McNemar
    pooled over (seed, episode) pairs (these models), Welch over the seeds (these recipes)."""
    return f"exact McNemar p = {format_p(mcnemar_p)}; over seeds, Welch p = {format_p(welch_p)}"


def format_mean_std(ms: dict, pct: bool = True) -> str:
    """'80.80 ± 0.86': as percentages with 2 decimals, or raw with 4 decimals when pct=False."""
    if pct:
        return f"{100 * ms['mean']:.2f} ± {100 * ms['std']:.2f}"
    return f"{ms['mean']:.4f} ± {ms['std']:.4f}"


# --- helpers -------------------------------------------------------------------------------


def _check(labels, probs) -> tuple[np.ndarray, np.ndarray]:
    """Labels as a bool array and probs as a float array, or a one-line SpomError."""
    try:
        y = np.asarray(labels)
        p = np.asarray(probs, dtype=float)
    except (TypeError, ValueError) as e:
        raise SpomError(f"labels and probs must be sequences of bools and numbers: {e}") from None
    if y.ndim != 1 or p.ndim != 1:
        raise SpomError(f"labels and probs must be flat sequences, got shapes {y.shape} and {p.shape}")
    if len(y) != len(p):
        raise SpomError(f"labels and probs differ in length: {len(y)} labels, {len(p)} probs")
    if len(y) == 0:
        raise SpomError("metrics need at least one sample, got none")
    # Accept bools and 0/1 numbers; None (unlabelled) or anything else is a mistake.
    if y.dtype != bool:
        if y.dtype.kind not in "iuf" or not np.isin(y, [0, 1]).all():
            raise SpomError("labels must be True/False (success/failure); unlabelled samples cannot be scored")
        y = y.astype(bool)
    bad = ~np.isfinite(p) | (p < 0) | (p > 1)
    if bad.any():
        i = int(np.argmax(bad))
        raise SpomError(f"probs must be finite and in [0, 1]: probs[{i}] = {p[i]}")
    return y, p


def _check_names(names, n: int, what: str):
    if names is None:
        return None
    names = list(names)
    if len(names) != n:
        raise SpomError(f"{what} has {len(names)} entries for {n} samples")
    return names


def _confusion(y: np.ndarray, pred: np.ndarray) -> dict:
    return {
        "tp": int((pred & y).sum()),
        "fp": int((pred & ~y).sum()),
        "tn": int((~pred & ~y).sum()),
        "fn": int((~pred & y).sum()),
    }


def _ratio(num: float, den: float) -> float:
    return float(num / den) if den else 0.0


def _groups(keys: list[str]):
    """(key, sample indices) for each distinct key, sorted by key so reports are stable."""
    keys_arr = np.array(keys, dtype=object)
    for key in sorted(set(keys)):
        yield key, np.flatnonzero(keys_arr == key)


def _bootstrap_ci(correct: np.ndarray, n_boot: int, seed: int) -> list[float]:
    rng = np.random.default_rng(seed)
    n = len(correct)
    accs = [correct[rng.integers(0, n, n)].mean() for _ in range(n_boot)]
    lo, hi = np.percentile(accs, [2.5, 97.5])
    return [float(lo), float(hi)]


def png_bytes(fig) -> bytes:
    """A figure rendered as PNG, in memory: drawn before any file is written."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()


def _save_png(fig, path: Path) -> None:
    atomic_write_bytes(path, png_bytes(fig))


# Figures are built with matplotlib.figure.Figure on the Agg canvas rather than pyplot: no global
# backend switch, and nothing left open in pyplot's registry to close.


def _confusion_figure(conf: dict):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # Rows: actual success / failure; columns: predicted success / failure.
    counts = np.array([[conf["tp"], conf["fn"]], [conf["fp"], conf["tn"]]])
    fig = Figure(figsize=(4, 3.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.imshow(counts, cmap="Blues", vmin=0)
    ticks = ["success", "failure"]
    ax.set_xticks([0, 1], ticks)
    ax.set_yticks([0, 1], ticks)
    ax.set_xlabel("predicted")
    ax.set_ylabel("actual")
    for (r, c), v in np.ndenumerate(counts):
        dark = v > counts.max() / 2
        ax.text(c, r, str(v), ha="center", va="center", color="white" if dark else "black")
    ax.set_title("Confusion matrix")
    fig.tight_layout()
    return fig


def _reliability_figure(bins: list[dict], ece_value: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.5, 4.5))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    full = [b for b in bins if b["count"]]
    width = bins[0]["hi"] - bins[0]["lo"]
    ax.bar([b["lo"] for b in full], [b["accuracy"] for b in full], width=width, align="edge",
           edgecolor="black", label="accuracy")
    # Hatched bar from accuracy up (or down) to mean confidence: the bin's calibration gap.
    ax.bar([b["lo"] for b in full], [b["confidence"] - b["accuracy"] for b in full], width=width,
           bottom=[b["accuracy"] for b in full], align="edge", color="tab:red", alpha=0.3,
           hatch="//", edgecolor="tab:red", label="gap to mean confidence")
    ax.plot([0, 1], [0, 1], "--", color="gray", label="perfect calibration")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("confidence of predicted class")
    ax.set_ylabel("accuracy")
    ax.set_title(f"Reliability (ECE = {ece_value:.3f})")
    ax.legend(loc="upper left")
    fig.tight_layout()
    return fig
