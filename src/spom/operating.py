"""Operating points: how P(success) becomes a decision, chosen on validation, never on test.

A checkpoint keeps its validation scores (the calibrated P(success) and the label of every
validation episode), so any operating point is computed from them when a model loads:

- ``default``: success when P >= 0.5, the paper's argmax rule (what reports use unless told).
- ``accuracy``: the threshold that maximises validation accuracy.
- ``precision:X``: the lowest threshold from which validation precision stays at or above X, for
  every higher threshold too (so a lucky upturn of the precision curve is never chosen), counted
  from the first threshold with at least 1/(1-X) predictions of success (fewer cannot show
  precision X): the most recall at that precision. A false "success" costs a robot most (it moves on after a failure).
  An empirical target: precision on new data is reported, not guaranteed.
- ``recall:X``: split conformal on the validation successes (class-conditional): the threshold is
  their floor((m+1)(1-X))-th smallest score, so a new success scores at or above it with
  probability >= X, in expectation over validation draws (exchangeability assumed).
- ``conformal:A``: split-conformal prediction sets with the score 1 - P(true label): q is the
  ceil((n+1)(1-A))-th smallest validation score; "success" is in the set when P >= 1 - q,
  "failure" when P <= q. One label in the set: that answer; both (or none): "unsure". The set
  holds the true label with probability >= 1 - A (coverage), in expectation over validation draws.
- ``threshold:T``: a fixed threshold T.

Vovk et al., Algorithmic Learning in a Random World (2005); Angelopoulos & Bates, "A Gentle
Introduction to Conformal Prediction" (2021), sections 1 and 4.1 (class-conditional).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from spom.errors import SpomError

DEFAULT = "default"
# What train runs and the demo report: the realised figures of each on test, against the target.
STANDARD = ("default", "accuracy", "precision:0.95", "recall:0.95", "conformal:0.1")
KINDS = ("default", "accuracy", "precision", "recall", "conformal", "threshold")
SUCCESS, FAILURE, UNSURE = "success", "failure", "unsure"


@dataclass(frozen=True)
class OperatingPoint:
    """name: the spec it came from; threshold: success when P >= threshold (conformal: when
    "success" is in the set); failure_at_most: conformal only, "failure" is in the set when
    P <= it; target: the precision / recall / 1 - A aimed at (None for default / accuracy)."""

    name: str
    threshold: float
    failure_at_most: float | None = None
    target: float | None = None

    @property
    def kind(self) -> str:
        return self.name.split(":")[0]

    def decide(self, p: float) -> str:
        """success, failure, or (conformal only) unsure."""
        if self.failure_at_most is None:
            return SUCCESS if p >= self.threshold else FAILURE
        has_success, has_failure = p >= self.threshold, p <= self.failure_at_most
        if has_success != has_failure:
            return SUCCESS if has_success else FAILURE
        return UNSURE

    def decide_many(self, probs) -> np.ndarray:
        return np.array([self.decide(float(p)) for p in np.asarray(probs, dtype=float)], dtype=object)

    def to_dict(self) -> dict:
        d = {"name": self.name, "threshold": self.threshold, "target": self.target}
        if self.failure_at_most is not None:
            d["failure_at_most"] = self.failure_at_most
        return d


def parse(spec: str) -> tuple[str, float | None]:
    """'precision:0.95' → ('precision', 0.95); a one-line SpomError naming the spec otherwise."""
    if not isinstance(spec, str) or not spec.strip():
        raise SpomError(f"operating point: empty (choose one of {', '.join(_forms())})")
    kind, _, value = spec.strip().partition(":")
    if kind not in KINDS:
        raise SpomError(f"operating point {spec!r}: unknown kind {kind!r} (choose one of {', '.join(_forms())})")
    if kind in ("default", "accuracy"):
        if value:
            raise SpomError(f"operating point {spec!r}: {kind!r} takes no value")
        return kind, None
    try:
        x = float(value)
    except ValueError:
        raise SpomError(f"operating point {spec!r}: {kind} needs a number, e.g. {kind}:{_example(kind)}") from None
    ok = 0.0 <= x <= 1.0 if kind == "threshold" else 0.0 < x < 1.0
    if not ok:
        raise SpomError(f"operating point {spec!r}: {kind} must be in {'[0, 1]' if kind == 'threshold' else '(0, 1)'}")
    return kind, x


def choose(spec: str, labels=None, probs=None) -> OperatingPoint:
    """The operating point `spec` names, computed from validation labels and P(success)."""
    kind, x = parse(spec)
    name = spec.strip()
    if kind == "default":
        return OperatingPoint(name, 0.5)
    if kind == "threshold":
        return OperatingPoint(name, x)
    y, p = _validation(labels, probs, name) if labels is not None and probs is not None else ((), ())
    if len(y) == 0:
        raise SpomError(f"operating point {name!r} needs the checkpoint's validation scores, which it "
                        "does not have (made before spom 0.3): use 'default' or 'threshold:T', or retrain")
    if kind == "accuracy":
        return OperatingPoint(name, _best_accuracy(y, p))
    if kind == "precision":
        return OperatingPoint(name, _precision_threshold(y, p, x, name), target=x)
    if kind == "recall":
        return OperatingPoint(name, _recall_threshold(y, p, x, name), target=x)
    q = conformal_quantile(np.where(y, 1.0 - p, p), x)
    return OperatingPoint(name, 1.0 - q, failure_at_most=q, target=1.0 - x)


def _validation(labels, probs, name: str) -> tuple[np.ndarray, np.ndarray]:
    """The validation scores a checkpoint keeps (config.json "validation": "label", booleans, and
    "p_success", probabilities in [0, 1], one of each per episode) as arrays; a SpomError naming
    the field when they are anything else (a checkpoint is data from elsewhere)."""
    where = f"operating point {name!r}: the checkpoint's validation scores"

    def as_list(v):
        if isinstance(v, np.ndarray):
            return v.tolist() if v.ndim == 1 else None
        return list(v) if isinstance(v, (list, tuple)) else None

    ys, ps = as_list(labels), as_list(probs)
    if ys is None or ps is None or len(ys) != len(ps):
        raise SpomError(f"{where} are malformed: 'validation.label' and 'validation.p_success' must be "
                        "lists of the same length")
    if not all(isinstance(v, (bool, np.bool_)) or (isinstance(v, (int, np.integer)) and v in (0, 1)) for v in ys):
        raise SpomError(f"{where} are malformed: 'validation.label' holds a value that is not a boolean")
    if not all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
               and 0.0 <= v <= 1.0 for v in ps):
        raise SpomError(f"{where} are malformed: 'validation.p_success' holds a value that is not a "
                        "probability in [0, 1]")
    return np.asarray(ys, dtype=bool), np.asarray(ps, dtype=float)


def conformal_quantile(scores, alpha: float) -> float:
    """The ceil((n+1)(1-alpha))-th smallest score; inf-like (1.0 here: every label in the set)
    when that rank exceeds n, i.e. too few validation scores for the level."""
    s = np.sort(np.asarray(scores, dtype=float))
    k = math.ceil((len(s) + 1) * (1.0 - alpha))
    return 1.0 if k > len(s) else float(s[k - 1])


def _best_accuracy(y: np.ndarray, p: np.ndarray) -> float:
    # Candidate thresholds: each distinct score (p >= t), and above the highest (all failure).
    cands = np.unique(np.concatenate([p, [np.nextafter(p.max(), 2.0)]]))
    acc = [((p >= t) == y).mean() for t in cands]
    best = max(acc)
    # Among equally good thresholds the one nearest 0.5: the calibrated model's own rule.
    return float(min((t for t, a in zip(cands, acc) if a == best), key=lambda t: abs(t - 0.5)))


def _precision_threshold(y: np.ndarray, p: np.ndarray, target: float, name: str) -> float:
    order = np.argsort(-p, kind="stable")
    ps, ys = p[order], y[order]
    support = np.arange(1, len(ys) + 1)  # predictions of success at each threshold
    precision = np.cumsum(ys) / support
    # Only the last of tied scores is a real threshold (p >= t takes every tie).
    last = np.r_[ps[1:] != ps[:-1], True]
    cands, prec, support = ps[last], precision[last], support[last]
    # Fewer than 1/(1-X) predictions cannot show precision X (one error already falls short):
    # the precision curve counts from there. Lowest threshold whose precision, and that of every
    # higher counted threshold, reaches the target.
    counted = support >= math.ceil(1.0 / (1.0 - target) - 1e-9)
    ok = np.minimum.accumulate((prec >= target) | ~counted) & counted
    if not ok.any():
        best = f"best {prec[counted].max():.3f}" if counted.any() else "too few validation scores"
        raise SpomError(f"operating point {name!r}: no threshold reaches precision {target} on the validation "
                        f"scores with at least {math.ceil(1.0 / (1.0 - target) - 1e-9)} predictions of success "
                        f"({best}); choose a lower target")
    return float(cands[np.flatnonzero(ok)[-1]])


def _recall_threshold(y: np.ndarray, p: np.ndarray, target: float, name: str) -> float:
    pos = np.sort(p[y])
    if not len(pos):
        raise SpomError(f"operating point {name!r}: the validation scores hold no success")
    j = math.floor((len(pos) + 1) * (1.0 - target))
    return 0.0 if j < 1 else float(pos[j - 1])


def realised(point: OperatingPoint, labels, probs) -> dict:
    """What the operating point gives on labelled data (e.g. test), beside its target: decisions
    made, precision / recall of "success" among them, accuracy, abstention rate, and coverage
    (the true label in the set: for a point with no "unsure", its accuracy)."""
    y = np.asarray(labels, dtype=bool)
    d = point.decide_many(probs)
    said_success, said_failure = d == SUCCESS, d == FAILURE
    answered = said_success | said_failure
    tp = int((said_success & y).sum())
    if point.failure_at_most is None:
        covered = (said_success == y)
    else:  # the set holds the label: success when p >= threshold, failure when p <= failure_at_most
        p = np.asarray(probs, dtype=float)
        covered = np.where(y, p >= point.threshold, p <= point.failure_at_most)
    n = len(y)
    correct = int(((said_success & y) | (said_failure & ~y)).sum())
    return {**point.to_dict(), "n": n,
            "precision": tp / int(said_success.sum()) if said_success.any() else None,
            "recall": tp / int(y.sum()) if y.any() else None,
            "accuracy": correct / n if n else None,
            "answered_accuracy": correct / int(answered.sum()) if answered.any() else None,
            "abstention_rate": float(1.0 - answered.mean()) if n else None,
            "coverage": float(np.mean(covered)) if n else None}


def chosen_table(specs, valid_labels, valid_probs, apply=OperatingPoint.to_dict) -> dict:
    """apply(point) for each spec chosen on validation; a target validation cannot reach is kept
    with its reason instead."""
    out = {}
    for spec in specs:
        try:
            out[spec] = apply(choose(spec, valid_labels, valid_probs))
        except SpomError as e:
            out[spec] = {"name": spec, "unavailable": str(e)}
    return out


def realised_table(specs, valid_labels, valid_probs, labels, probs) -> dict:
    """realised() on (labels, probs) of each spec chosen on validation (chosen_table)."""
    return chosen_table(specs, valid_labels, valid_probs, lambda point: realised(point, labels, probs))


def describe_realised(r: dict) -> str:
    """One line of an operating point's realised figures (realised()) against its target."""
    if "unavailable" in r:
        return f"{r['name']:<15} unavailable: {r['unavailable']}"
    figures = ", ".join(f"{k} {r[k]:.3f}" for k in ("precision", "recall", "coverage", "abstention_rate")
                        if r.get(k) is not None)
    target = f" (target {r['target']:.2f})" if r.get("target") is not None else ""
    return f"{r['name']:<15} threshold {r['threshold']:.3f}{target}: {figures}"


def _forms() -> list[str]:
    return ["default", "accuracy", "precision:X", "recall:X", "conformal:A", "threshold:T"]


def _example(kind: str) -> str:
    return {"precision": "0.95", "recall": "0.95", "conformal": "0.1", "threshold": "0.5"}[kind]
