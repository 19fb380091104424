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


def test_import_does_not_load_matplotlib():
    code = "import sys, spom.metrics; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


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
