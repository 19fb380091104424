"""Operating points: chosen on validation scores, they keep their targets on new data."""

import json

import numpy as np
import pytest

from conftest import run
from spom.errors import SpomError
from spom.operating import choose, conformal_quantile, parse, realised


def scores(rng, n, sep=1.5, base_rate=0.5):
    """Labels and calibrated-looking P(success): logits N(±sep, 1)."""
    y = rng.random(n) < base_rate
    logit = rng.normal(np.where(y, sep, -sep), 1.0)
    return y, 1.0 / (1.0 + np.exp(-logit))


@pytest.mark.parametrize("spec, kind, value", [("default", "default", None), ("accuracy", "accuracy", None),
                                               ("precision:0.95", "precision", 0.95), (" recall:0.9 ", "recall", 0.9),
                                               ("conformal:0.1", "conformal", 0.1), ("threshold:0", "threshold", 0.0)])
def test_parse(spec, kind, value):
    assert parse(spec) == (kind, value)


@pytest.mark.parametrize("spec, words", [("", "empty"), ("f1", "unknown kind 'f1'"), ("precision", "needs a number"),
                                         ("precision:high", "needs a number"), ("recall:1", "(0, 1)"),
                                         ("conformal:0", "(0, 1)"), ("threshold:1.5", "[0, 1]"),
                                         ("accuracy:0.9", "takes no value")])
def test_bad_specs_are_one_line_errors(spec, words):
    with pytest.raises(SpomError, match="operating point") as e:
        parse(spec)
    assert words in str(e.value) and "\n" not in str(e.value)


def test_conformal_coverage_holds_over_resamples():
    """Split conformal: over 200 draws of validation (n=100) and test (n=500) data, the mean
    realised coverage is at least 1 - alpha, and no more than 1 - alpha + 1/(n+1) beyond noise:
    a real guarantee, not a vacuous 'always unsure'."""
    rng = np.random.default_rng(0)
    for alpha in (0.05, 0.1, 0.2):
        cov, abstain = [], []
        for _ in range(200):
            vy, vp = scores(rng, 100)
            ty, tp = scores(rng, 500)
            r = realised(choose(f"conformal:{alpha}", vy, vp), ty, tp)
            cov.append(r["coverage"])
            abstain.append(r["abstention_rate"])
        assert np.mean(cov) >= 1 - alpha - 0.005, alpha
        assert np.mean(cov) <= 1 - alpha + 1 / 101 + 0.01, alpha
        assert np.mean(abstain) < 0.9


def test_recall_target_holds_over_resamples():
    rng = np.random.default_rng(1)
    for target in (0.9, 0.95):
        recalls = []
        for _ in range(200):
            vy, vp = scores(rng, 200)
            ty, tp = scores(rng, 500)
            recalls.append(realised(choose(f"recall:{target}", vy, vp), ty, tp)["recall"])
        assert np.mean(recalls) >= target - 0.005


def test_precision_target_is_reached_on_new_data_and_trades_recall():
    rng = np.random.default_rng(2)
    prec, rec, rec_default = [], [], []
    for _ in range(100):
        vy, vp = scores(rng, 400)
        ty, tp = scores(rng, 1000)
        r = realised(choose("precision:0.95", vy, vp), ty, tp)
        prec.append(r["precision"])
        rec.append(r["recall"])
        rec_default.append(realised(choose("default"), ty, tp)["recall"])
    assert np.mean(prec) >= 0.95 - 0.01  # empirical, not guaranteed: close to the target
    assert np.mean(rec) < np.mean(rec_default)  # bought with recall


def test_precision_target_out_of_reach_says_so():
    y = np.array([True, False, True, False])
    p = np.array([0.9, 0.95, 0.6, 0.1])
    with pytest.raises(SpomError, match="no threshold reaches precision 0.95 .* at least 20 predictions"):
        choose("precision:0.95", y, p)  # 4 scores cannot show 95 %
    with pytest.raises(SpomError, match=r"precision 0.7 .* at least 4 predictions .*\(best 0.500\)"):
        choose("precision:0.7", y, p)
    assert choose("precision:0.6", y, p).threshold == 0.6  # 2 of the top 3


def test_precision_point_ignores_a_later_upturn():
    # From the top: 20 successes (precision 1), 10 failures (down to 0.667), 20 successes (back
    # up to 0.8). Target 0.75 holds down to the 6th failure (20/26); the upturn below is not used.
    p = np.linspace(1.0, 0.0, 50)
    y = np.r_[np.ones(20, bool), np.zeros(10, bool), np.ones(20, bool)]
    assert choose("precision:0.75", y, p).threshold == pytest.approx(p[25])
    # A confident failure at the very top does not make a target unreachable.
    y2 = y.copy()
    y2[0] = False
    assert choose("precision:0.75", y2, p).threshold < p[19]


def test_accuracy_point_finds_a_shifted_boundary():
    rng = np.random.default_rng(3)
    y = rng.random(2000) < 0.5
    p = np.clip(np.where(y, rng.uniform(0.3, 1.0, 2000), rng.uniform(0.0, 0.3, 2000)), 0, 1)
    t = choose("accuracy", y, p).threshold
    assert 0.28 <= t <= 0.32
    assert realised(choose("accuracy", y, p), y, p)["accuracy"] == 1.0


def test_conformal_decisions_and_quantile():
    assert conformal_quantile([0.1, 0.2, 0.3, 0.4], 0.5) == 0.3  # ceil(5 * 0.5) = 3rd smallest
    assert conformal_quantile([0.1, 0.2], 0.1) == 1.0  # too few scores for the level: every label
    y = np.array([True] * 50 + [False] * 50)
    p = np.r_[np.linspace(0.4, 1.0, 50), np.linspace(0.0, 0.6, 50)]
    point = choose("conformal:0.2", y, p)
    assert point.failure_at_most is not None and point.target == pytest.approx(0.8)
    assert point.decide(0.99) == "success" and point.decide(0.01) == "failure"
    assert point.decide(0.5) == "unsure"  # in the band where both labels are plausible
    r = realised(point, y, p)
    assert r["abstention_rate"] > 0 and r["coverage"] >= 0.8 and r["answered_accuracy"] >= 0.8


def test_points_need_validation_scores():
    assert choose("default").threshold == 0.5 and choose("threshold:0.7").threshold == 0.7
    with pytest.raises(SpomError, match="validation scores"):
        choose("accuracy")


def test_checkpoint_keeps_validation_scores_and_points(trained_run, synthetic_dataset):
    from spom.data.layout import read_dataset

    config = json.loads((trained_run / "checkpoint" / "config.json").read_text())
    valid = read_dataset(synthetic_dataset).split("valid")
    v = config["validation"]
    assert len(v["p_success"]) == len(valid) and v["label"] == [e.label for e in valid]
    assert set(config["operating_points"]) == {"default", "accuracy", "precision:0.95", "recall:0.95",
                                               "conformal:0.1"}
    import spom

    pred = spom.load(trained_run, device="cpu", operating_point="recall:0.95")
    assert pred.threshold == choose("recall:0.95", v["label"], v["p_success"]).threshold
    assert pred.operating_point.name == "recall:0.95"
    report = json.loads((trained_run / "test_report.json").read_text())
    assert report["operating_points"]["conformal:0.1"]["target"] == pytest.approx(0.9)


def test_legacy_checkpoint_has_only_fixed_points():
    from pathlib import Path

    import spom

    legacy = next(p for p in sorted((Path(__file__).parent / "data" / "legacy").iterdir()) if p.is_dir())
    assert spom.load(legacy, device="cpu").threshold == 0.5
    assert spom.load(legacy, device="cpu", operating_point="threshold:0.8").threshold == 0.8
    with pytest.raises(SpomError, match="made before spom 0.3"):
        spom.load(legacy, device="cpu", operating_point="conformal:0.1")


def test_cli_operating_points(trained_run, synthetic_dataset, test_episode, tmp_path, capsys):
    code, out, err = run(capsys, "predict", "--checkpoint", trained_run, "--instruction", test_episode.instruction,
                         "--before", test_episode.before, "--after", test_episode.after, "--json",
                         "--operating-point", "conformal:0.1", "--device", "cpu")
    assert code == 0, err
    answer = json.loads(out)
    assert answer["operating_point"] == "conformal:0.1" and answer["decision"] in ("success", "failure", "unsure")
    assert answer["success"] == (answer["decision"] == "success")
    report = tmp_path / "r.json"
    code, out, err = run(capsys, "eval", "--checkpoint", trained_run, "--data", synthetic_dataset, "--report", report,
                         "--cache", tmp_path / "cache", "--operating-point", "recall:0.95", "--device", "cpu")
    assert code == 0, err
    r = json.loads(report.read_text())
    assert r["operating_point"]["name"] == "recall:0.95" and "operating point recall:0.95" in out
    assert r["threshold"] == r["operating_point"]["threshold"]
    assert r["recall"] == pytest.approx(r["operating_point"]["recall"])
    code, out, err = run(capsys, "predict", "--checkpoint", trained_run, "--instruction", "x", "--before",
                         test_episode.before, "--after", test_episode.after, "--operating-point", "precison:0.9")
    assert code == 2 and "unknown kind 'precison'" in err and len(err.strip().splitlines()) == 1
