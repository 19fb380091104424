import json
import math
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from spom.errors import SpomError
from spom.metrics import auroc, classification_report, ece, format_mean_std, mcnemar, mean_std, write_report

REPORT_KEYS = {
    "n", "threshold", "accuracy", "balanced_accuracy", "precision", "recall", "f1", "auroc",
    "ece", "brier", "confusion", "per_task", "per_failure_mode", "accuracy_ci95",
}

# Small case worked by hand. Predictions at 0.5: T, T, F, T, F.
LABELS = [True, True, True, False, False]
PROBS = [0.9, 0.6, 0.4, 0.7, 0.1]


def test_small_case_by_hand():
    r = classification_report(LABELS, PROBS)
    assert set(r) == REPORT_KEYS
    assert r["n"] == 5 and r["threshold"] == 0.5
    assert r["confusion"] == {"tp": 2, "fp": 1, "tn": 1, "fn": 1}
    assert r["accuracy"] == pytest.approx(3 / 5)
    assert r["precision"] == pytest.approx(2 / 3)
    assert r["recall"] == pytest.approx(2 / 3)
    assert r["f1"] == pytest.approx(2 / 3)
    # Mean of recall on successes (2/3) and on failures (1/2).
    assert r["balanced_accuracy"] == pytest.approx(7 / 12)
    # Successes beat failures in 4 of the 6 pairs.
    assert r["auroc"] == pytest.approx(4 / 6)
    # (0.1² + 0.4² + 0.6² + 0.7² + 0.1²) / 5
    assert r["brier"] == pytest.approx(1.03 / 5)


def test_threshold_moves_predictions():
    r = classification_report(LABELS, PROBS, threshold=0.65)
    # Predictions: T, F, F, T, F.
    assert r["confusion"] == {"tp": 1, "fp": 1, "tn": 1, "fn": 2}


def test_precision_is_zero_without_predicted_positives():
    r = classification_report([True, False], [0.1, 0.2])
    assert r["precision"] == 0.0 and r["recall"] == 0.0 and r["f1"] == 0.0


def _pairwise_auroc(labels, probs):
    labels, probs = np.asarray(labels), np.asarray(probs)
    pos, neg = probs[labels], probs[~labels]
    wins = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return wins / (len(pos) * len(neg))


def test_auroc_matches_pairwise_definition_with_ties():
    rng = np.random.default_rng(1)
    labels = rng.random(300) < 0.4
    # One decimal: many tied scores, within and across classes.
    probs = np.round(np.clip(rng.random(300) * 0.6 + labels * 0.3, 0, 1), 1)
    assert auroc(labels, probs) == pytest.approx(_pairwise_auroc(labels, probs))


def test_auroc_edge_cases():
    assert auroc([True, True, False, False], [0.9, 0.8, 0.3, 0.1]) == 1.0
    assert auroc([True, False, True, False], [0.5, 0.5, 0.5, 0.5]) == 0.5
    assert auroc([True, True], [0.2, 0.9]) is None
    assert classification_report([False, False], [0.2, 0.9])["auroc"] is None


def test_ece_zero_when_bins_are_calibrated():
    # 0.8 confident in success, right 8 times in 10; 0.8 confident in failure, right 4 in 5.
    labels = [True] * 8 + [False] * 2 + [True] + [False] * 4
    probs = [0.8] * 10 + [0.2] * 5
    assert ece(labels, probs) == pytest.approx(0.0, abs=1e-12)


def test_ece_by_hand():
    # Confidence of the predicted class: 0.9, 0.6, 0.6, 0.7, 0.9; correct: T, T, F, F, T.
    # Bin (0.8, 0.9]: acc 1, conf 0.9, 2 samples -> 0.1 * 2/5
    # Bin (0.5, 0.6]: acc 0.5, conf 0.6, 2 samples -> 0.1 * 2/5
    # Bin (0.6, 0.7]: acc 0, conf 0.7, 1 sample -> 0.7 * 1/5
    assert classification_report(LABELS, PROBS)["ece"] == pytest.approx(0.04 + 0.04 + 0.14)


def test_per_task_and_per_failure_mode():
    tasks = ["pick", "pick", "push", "push", "push"]
    modes = [None, None, None, "slip", "miss"]
    r = classification_report(LABELS, PROBS, tasks=tasks, failure_modes=modes)
    assert r["per_task"] == {
        "pick": {"n": 2, "accuracy": 1.0, "confusion": {"tp": 2, "fp": 0, "tn": 0, "fn": 0}},
        "push": {"n": 3, "accuracy": pytest.approx(1 / 3),
                 "confusion": {"tp": 0, "fp": 1, "tn": 1, "fn": 1}},
    }
    assert r["per_failure_mode"] == {
        "success": {"n": 3, "accuracy": pytest.approx(2 / 3)},
        "slip": {"n": 1, "accuracy": 0.0},
        "miss": {"n": 1, "accuracy": 1.0},
    }


def test_groups_are_empty_without_names_and_failures_without_mode_are_unknown():
    r = classification_report(LABELS, PROBS)
    assert r["per_task"] == {} and r["per_failure_mode"] == {}
    r = classification_report(LABELS, PROBS, failure_modes=[None] * 5)
    assert r["per_failure_mode"] == {
        "success": {"n": 3, "accuracy": pytest.approx(2 / 3)},
        "unknown": {"n": 2, "accuracy": 0.5},
    }


def test_bootstrap_ci_contains_accuracy_and_is_deterministic():
    rng = np.random.default_rng(0)
    labels = rng.random(200) < 0.5
    probs = np.clip(labels * 0.4 + rng.random(200) * 0.6, 0, 1)
    a = classification_report(labels, probs, seed=3)
    b = classification_report(labels, probs, seed=3)
    lo, hi = a["accuracy_ci95"]
    assert lo < a["accuracy"] < hi
    assert hi - lo < 0.2
    assert a["accuracy_ci95"] == b["accuracy_ci95"]
    assert classification_report(labels, probs, seed=4)["accuracy_ci95"] != a["accuracy_ci95"]


def test_write_report_writes_json_and_pngs(tmp_path):
    report = classification_report(LABELS, PROBS, tasks=["a"] * 5, failure_modes=[None] * 5)
    path = tmp_path / "eval" / "report.json"
    written = write_report(report, path, labels=LABELS, probs=PROBS)

    assert written == [path, tmp_path / "eval" / "report_confusion.png",
                       tmp_path / "eval" / "report_reliability.png"]
    loaded = json.loads(path.read_text())
    assert set(loaded) == REPORT_KEYS
    assert set(loaded["confusion"]) == {"tp", "fp", "tn", "fn"}
    assert loaded["accuracy"] == report["accuracy"]
    for png in written[1:]:
        with Image.open(png) as im:
            im.verify()
            assert im.format == "PNG"
            assert im.size[0] > 0 and im.size[1] > 0
    # Atomic writes leave no temp files behind.
    assert sorted(p.name for p in path.parent.iterdir()) == sorted(p.name for p in written)


def test_write_report_without_probs_and_single_class_is_valid_json(tmp_path):
    report = classification_report([True, True], [0.7, 0.9])
    written = write_report(report, tmp_path / "r.json")
    assert [p.name for p in written] == ["r.json", "r_confusion.png"]
    assert "\"auroc\": null" in (tmp_path / "r.json").read_text()
    with pytest.raises(SpomError):
        write_report(report, tmp_path / "r.json", labels=[True, True])


@pytest.mark.parametrize(
    "labels, probs",
    [
        ([True, False], [0.5]),  # length mismatch
        ([True], [1.5]),  # out of range
        ([True], [-0.1]),
        ([True, False], [0.5, float("nan")]),
        ([True], [float("inf")]),
        ([], []),
        ([None, True], [0.5, 0.5]),  # unlabelled
        ([True], ["high"]),
    ],
)
def test_bad_inputs_raise_spom_error(labels, probs):
    with pytest.raises(SpomError) as e:
        classification_report(labels, probs)
    assert "\n" not in str(e.value)


def test_bad_threshold_and_group_length_raise_spom_error():
    with pytest.raises(SpomError):
        classification_report(LABELS, PROBS, threshold=2)
    with pytest.raises(SpomError):
        classification_report(LABELS, PROBS, tasks=["a"])


def test_mean_std_and_format():
    ms = mean_std([0.80, 0.82, 0.81])
    assert ms["mean"] == pytest.approx(0.81)
    # Sample std: sqrt((0.01² + 0.01² + 0²) / 2) = 0.01
    assert ms["std"] == pytest.approx(0.01)
    assert ms["n"] == 3 and ms["values"] == [0.80, 0.82, 0.81]
    assert format_mean_std(ms) == "81.00 ± 1.00"
    assert format_mean_std(ms, pct=False) == "0.8100 ± 0.0100"
    assert mean_std([0.7])["std"] == 0.0
    assert format_mean_std({"mean": 0.808, "std": 0.0086}) == "80.80 ± 0.86"


@pytest.mark.parametrize("values", [[], [0.5, math.nan], [0.5, None]])
def test_mean_std_rejects_bad_values(values):
    with pytest.raises(SpomError):
        mean_std(values)


def test_import_does_not_load_matplotlib_or_scipy():
    code = "import sys, spom.metrics; print('matplotlib' in sys.modules, 'scipy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False False"


def test_mcnemar_counts_discordant_pairs_and_gives_the_exact_p_value():
    a = [True] * 3 + [False] * 1 + [True] * 6  # 3 right only for a, 1 only for b, 6 both right
    b = [False] * 3 + [True] * 1 + [True] * 6
    r = mcnemar(a, b)
    assert (r["n"], r["only_a_correct"], r["only_b_correct"]) == (10, 3, 1)
    assert r["p_value"] == pytest.approx(2 * (1 + 4) / 16)  # 2 * P(X <= 1), X ~ Binomial(4, 1/2)
    assert mcnemar(a, a)["p_value"] == 1.0  # no discordant pairs: no evidence either way
    assert mcnemar([True] * 10, [False] * 10)["p_value"] == pytest.approx(2 / 2 ** 10)
    with pytest.raises(SpomError, match="equal-length"):
        mcnemar([True, False], [True])


def _exact_mcnemar_p(b: int, c: int) -> float:
    """The former implementation's value, exactly: 2 * sum_{i<=min(b,c)} C(n, i) / 2^n capped at 1,
    in integers (binomial coefficients by the recurrence C(n, i+1) = C(n, i) (n-i) / (i+1))."""
    n, k = b + c, min(b, c)
    if n == 0:
        return 1.0
    total, term = 0, 1
    for i in range(k + 1):
        total += term
        term = term * (n - i) // (i + 1)
    return min(1.0, 2 * total / 2 ** n)


@pytest.mark.parametrize("b, c", [(0, 0), (0, 1), (1, 0), (2, 2), (3, 1), (1, 7), (0, 12), (20, 15),
                                  (15, 20), (60, 90), (480, 520), (1000, 1100), (4900, 5100),
                                  (5000, 5000), (0, 10000)])
def test_mcnemar_p_value_matches_the_exact_binomial_sum(b, c):
    a = [True] * b + [False] * c + [True] * 5 + [False] * 2  # 5 both right, 2 both wrong
    other = [False] * b + [True] * c + [True] * 5 + [False] * 2
    r = mcnemar(a, other)
    assert set(r) == {"n", "only_a_correct", "only_b_correct", "p_value"}
    assert (r["n"], r["only_a_correct"], r["only_b_correct"]) == (b + c + 7, b, c)
    assert type(r["p_value"]) is float
    assert r["p_value"] == pytest.approx(_exact_mcnemar_p(b, c), rel=1e-9, abs=1e-300)


def test_mcnemar_small_cases_by_hand():
    # n = 5 discordant, 1 vs 4: 2 * (C(5,0) + C(5,1)) / 2^5 = 12/32.
    assert mcnemar([True] + [False] * 4, [False] + [True] * 4)["p_value"] == pytest.approx(12 / 32)
    # n = 6, 0 vs 6: 2 / 64.
    assert mcnemar([False] * 6, [True] * 6)["p_value"] == pytest.approx(2 / 64)
    # n = 7, 3 vs 4: 2 * (1 + 7 + 21 + 35) / 128 = 1, capped.
    assert mcnemar([True] * 3 + [False] * 4, [False] * 3 + [True] * 4)["p_value"] == 1.0
    # n = 1: 2 * 1/2 = 1.
    assert mcnemar([True], [False])["p_value"] == 1.0


def _random_scores(seed, n=400, decimals=None):
    rng = np.random.default_rng(seed)
    labels = rng.random(n) < 0.6
    probs = np.clip(rng.random(n) * 0.7 + labels * 0.25, 0, 1)
    return labels, (np.round(probs, decimals) if decimals is not None else probs)


@pytest.mark.parametrize("seed, decimals", [(0, None), (1, 1), (2, 2), (3, 0)])
def test_auroc_matches_sklearn(seed, decimals):
    metrics = pytest.importorskip("sklearn.metrics")
    labels, probs = _random_scores(seed, decimals=decimals)  # rounding makes ties
    assert auroc(labels, probs) == pytest.approx(metrics.roc_auc_score(labels, probs), rel=1e-12)


def _confidence_ece_by_numpy(labels, probs, threshold, n_bins):
    """The standard equal-width-bin ECE over the *predicted class's* confidence (spom's
    definition; Guo et al. 2017), bins (lo, hi] with 0 in the first."""
    labels, probs = np.asarray(labels, bool), np.asarray(probs, float)
    pred = probs >= threshold
    conf = np.where(pred, probs, 1 - probs)
    correct = pred == labels
    which = np.clip(np.ceil(conf * n_bins).astype(int) - 1, 0, n_bins - 1)
    total = 0.0
    for i in range(n_bins):
        m = which == i
        if m.any():
            total += abs(correct[m].mean() - conf[m].mean()) * m.mean()
    return total


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ece_matches_the_standard_confidence_ece(seed):
    labels, probs = _random_scores(seed)
    for n_bins in (5, 10, 15):
        assert ece(labels, probs, 0.5, n_bins) == pytest.approx(
            _confidence_ece_by_numpy(labels, probs, 0.5, n_bins), rel=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reliability_bins_match_sklearn_calibration_curve(seed):
    """sklearn's calibration_curve bins P(y = 1) itself, not the predicted class's confidence. Like
    with like: give it y = 'prediction correct' and prob = the predicted class's confidence, which
    is what spom's reliability diagram and ECE bin (at threshold 0.5 the confidence is >= 0.5, so
    only the upper half of the bins is used)."""
    calibration = pytest.importorskip("sklearn.calibration")
    from spom.metrics import reliability_bins

    labels, probs = _random_scores(seed)
    pred = probs >= 0.5
    conf = np.where(pred, probs, 1 - probs)
    correct = pred == labels
    prob_true, prob_pred = calibration.calibration_curve(correct, conf, n_bins=10, strategy="uniform")
    bins = [b for b in reliability_bins(labels, probs, 0.5, 10) if b["count"]]
    # No confidence falls exactly on an inner edge here, where sklearn's bins are [lo, hi).
    edges = np.linspace(0, 1, 11)[1:-1]
    assert not np.isclose(conf[:, None], edges[None, :]).any()
    assert [b["accuracy"] for b in bins] == pytest.approx(list(prob_true), rel=1e-12)
    assert [b["confidence"] for b in bins] == pytest.approx(list(prob_pred), rel=1e-12)
    # The ECE is these bins' gaps weighted by their share of the samples.
    counts = np.array([b["count"] for b in bins])
    expected = float(np.sum(np.abs(prob_true - prob_pred) * counts / counts.sum()))
    assert ece(labels, probs, 0.5, 10) == pytest.approx(expected, rel=1e-12)
