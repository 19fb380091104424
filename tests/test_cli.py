"""The `spom` command as a user runs it: outputs, report files, and one-line errors (exit 2)."""

import json
import subprocess
import sys

import pytest
from PIL import Image

from spom.data.layout import read_dataset
from conftest import run

REPORT_KEYS = {"accuracy", "balanced_accuracy", "precision", "recall", "f1", "auroc", "ece", "brier",
               "confusion", "n", "per_task", "per_failure_mode"}


def test_predict_json_as_a_subprocess(trained_run, test_episode):
    r = subprocess.run([sys.executable, "-m", "spom.cli", "predict", "--checkpoint", str(trained_run / "checkpoint"),
                        "--instruction", test_episode.instruction, "--before", str(test_episode.before),
                        "--after", str(test_episode.after), "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"p_success", "success", "decision", "threshold", "operating_point", "representations",
                        "device"}
    assert out["operating_point"] == "default" and out["threshold"] == 0.5
    from spom.device import resolve_device

    assert out["device"].startswith(str(resolve_device("auto").type)) and out["device"].endswith("fp32)")
    assert 0 <= out["p_success"] <= 1 and out["success"] == (out["p_success"] >= out["threshold"])
    assert out["representations"]["SR"] == ["efficientnet-lite0-stage3:pooled", "efficientnet-lite0-stage3:grid"]


def test_eval_writes_report_and_plots(trained_run, synthetic_dataset, tmp_path, capsys):
    report = tmp_path / "out" / "r.json"
    code, out, _ = run(capsys, "eval", "--checkpoint", trained_run, "--data", synthetic_dataset,
                       "--report", report, "--cache", tmp_path / "cache")
    assert code == 0 and "accuracy" in out and "representations used" in out
    r = json.loads(report.read_text())
    assert REPORT_KEYS <= set(r) and set(r["confusion"]) == {"tp", "fp", "tn", "fn"}
    assert r["n"] == 8 == sum(r["confusion"].values())
    assert set(r["per_task"]) == {"drawer-open", "drawer-close"}
    assert {"success", "early_stop", "instruction_swap"} == set(r["per_failure_mode"])
    for png in ("r_confusion.png", "r_reliability.png"):
        assert Image.open(report.parent / png).size[0] > 100


def test_eval_no_labels_writes_predictions(trained_run, synthetic_dataset, tmp_path, capsys):
    code, _, _ = run(capsys, "eval", "--checkpoint", trained_run, "--data", synthetic_dataset, "--split", "valid",
                     "--report", tmp_path / "p.json", "--no-labels", "--cache", tmp_path / "c")
    rows = json.loads((tmp_path / "p.json").read_text())["predictions"]
    assert code == 0 and len(rows) == 8 and all(0 <= r["p_success"] <= 1 for r in rows)


def _assert_one_line_error(code, err, needle):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("spom: error:") and needle in lines[0], err


def test_predict_bad_inputs(trained_run, test_episode, tmp_path, capsys):
    ck = trained_run / "checkpoint"
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"\xff\xd8 not really")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    cases = [(["--instruction", "open", "--before", tmp_path / "none.png", "--after", test_episode.after], "none.png"),
             (["--instruction", "open", "--before", bad, "--after", test_episode.after], "bad.jpg"),
             (["--instruction", "open", "--before", test_episode.before, "--after", empty], "empty.png: image file is empty"),
             (["--instruction", "  ", "--before", test_episode.before, "--after", test_episode.after], "--instruction")]
    for args, needle in cases:
        code, _, err = run(capsys, "predict", "--checkpoint", ck, *args)
        _assert_one_line_error(code, err, needle)
    code, _, err = run(capsys, "predict", "--checkpoint", tmp_path / "nock", "--instruction", "x",
                       "--before", test_episode.before, "--after", test_episode.after)
    _assert_one_line_error(code, err, "nock: checkpoint not found")


def test_train_and_eval_errors_leave_nothing_behind(trained_run, synthetic_dataset, tmp_path, capsys):
    code, _, err = run(capsys, "train", "--data", synthetic_dataset, "--out", tmp_path / "r", "--preset", "huge")
    _assert_one_line_error(code, err, "unknown preset 'huge'")
    only_test = tmp_path / "only_test"
    only_test.mkdir()
    (only_test / "test").symlink_to(synthetic_dataset / "test")
    (only_test / "info.json").write_text((synthetic_dataset / "info.json").read_text())
    code, _, err = run(capsys, "train", "--data", only_test, "--out", tmp_path / "r2")
    _assert_one_line_error(code, err, "no 'train' split (found: test)")
    assert not (tmp_path / "r2").exists()
    code, _, err = run(capsys, "eval", "--checkpoint", trained_run, "--data", only_test, "--split", "valid",
                       "--report", tmp_path / "e.json")
    _assert_one_line_error(code, err, "no 'valid' split")
    assert not (tmp_path / "e.json").exists()
