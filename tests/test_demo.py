"""The main job end to end on real Meta-World rollouts (a handful of episodes)."""

import json
import subprocess
import sys

from spom import demo_recipe as recipe
from spom.cli import main
from spom.data.layout import read_dataset
from spom.data.metaworld import DEFAULT_HELDOUT_TASKS
from spom.predict import Predictor

REPORT_KEYS = {"accuracy", "balanced_accuracy", "precision", "recall", "f1", "auroc", "ece", "brier",
               "confusion", "n", "per_task", "per_failure_mode"}


def test_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--episodes", "20", "--seeds", "0", "--epochs", "2"]) == 0
    text = capsys.readouterr().out
    for name in ("λ-Repformer", "instruction+after", "instruction only"):
        assert name in text
    assert "instruction-swap accuracy" in text and "P(success) =" in text and "representations used" in text
    report = json.loads((out / "report.json").read_text())
    # each training rollout also seen from a camera drawn around the table, as a training episode
    train = [e.extra for e in read_dataset(out / "data").split("train")]
    assert len([x for x in train if x["camera"] == "orbit"]) == len(train) // 2
    # which the λ-Repformer trains on; the sanity models on each rollout's own camera only
    assert {name: s["train_episodes"] for name, s in report["seeds"].items()} == \
        {"contrastive": len(train), "after_only": len(train) // 2, "instruction_only": len(train) // 2}
    assert f"training episodes: λ-Repformer {len(train)}, instruction+after {len(train) // 2}" in text
    assert REPORT_KEYS <= set(report) and report["n"] == sum(report["confusion"].values()) > 0
    assert set(report["seeds"]) == {"contrastive", "after_only", "instruction_only"}
    for c in report["comparisons"].values():  # paired over the same test episodes
        assert c["n"] == report["n"] and 0 <= c["only_a_correct"] + c["only_b_correct"] <= c["n"]
        assert 0 < c["p_value"] <= 1 and f"{c['only_a_correct']} test episodes right only for λ-Repformer" in text
        assert c["welch_p_value"] is None and "Welch p = –" in text  # one seed: no test over seeds
    assert report["representations"]["SR"] and report["representations"]["AR"] == []
    # the test episodes again, from cameras training never saw: reported beside test
    held = report["seeds"]["contrastive"]["held_out"]["test-camera"]
    assert held["n"] == report["n"] and 0 <= held["accuracy"]["mean"] <= 1
    assert "SP-MW test-camera split (held out: cameras corner" in text
    # and episodes of tasks training never saw (3 per 20 build episodes), per task
    unseen = report["seeds"]["contrastive"]["held_out"]["test-task"]
    assert unseen["n"] == 3 and set(unseen["per_task"]) <= set(DEFAULT_HELDOUT_TASKS)
    assert "SP-MW test-task split (held out: tasks " in text
    # and the test episodes asked in sentences training never read
    asked = report["seeds"]["contrastive"]["held_out"]["test-paraphrase"]
    assert asked["n"] == report["n"] and 0 <= asked["accuracy"]["mean"] <= 1
    assert "SP-MW test-paraphrase split (held out: instructions in sentences training never read)" in text
    # and every rollout of a platform training never saw (SP-Panda: 1 per 8 build episodes, at least 10)
    other = report["seeds"]["contrastive"]["held_out"]["test-platform"]
    assert other["n"] == 10 and set(other["per_platform"]) == {"panda-gym"}
    assert not any(e.frames for e in read_dataset(out / "data").split("test-platform"))  # built without videos
    assert "SP-Panda test-platform split (held out: platforms panda-gym), 10 episodes" in text
    # operating points chosen on validation, realised on test against their targets
    points = report["operating_points"]
    assert set(points) == {"default", "accuracy", "precision:0.95", "recall:0.95", "conformal:0.1"}
    assert "operating points (chosen on validation" in text and "conformal:0.1" in text
    conformal = points["conformal:0.1"]
    assert conformal["target"] == 0.9 and 0 <= conformal["coverage"] <= 1
    pred = Predictor.load(out / "checkpoint")
    assert pred.config["dataset"]["root"] == str(out / "data")
    # A rerun reuses the dataset and the cached features.
    assert main(["demo", "--out", str(out), "--episodes", "20", "--seeds", "0", "--epochs", "1"]) == 0
    assert "0 computed" in capsys.readouterr().out


def test_demo_help_states_the_recipe_without_loading_torch():
    # the defaults printed are the ones run_demo uses, and asking for them starts no model stack
    code = ("import sys; from spom.cli import main\n"
            "try:\n    main(['demo', '--help'])\nexcept SystemExit:\n    pass\n"
            "print('torch loaded' if 'torch' in sys.modules else 'torch not loaded')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "torch not loaded" in out
    flat = " ".join(out.split())
    assert f"(default: {recipe.EPISODES})" in flat
    assert f"(default: {recipe.EPOCHS}," in flat
    assert "(default: " + " ".join(map(str, recipe.SEEDS)) + ")" in flat
