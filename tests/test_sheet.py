"""The error sheet: the most confident wrong answers first, each with its images and facts."""

from __future__ import annotations

import json

import numpy as np
from PIL import Image

from conftest import run
from spom.data.layout import read_dataset
from spom.sheet import hardest_errors, write_error_sheet


def test_hardest_errors_are_the_confident_wrong_ones_first():
    labels = [True, True, False, False, None, True]
    probs = [0.9, 0.1, 0.45, 0.99, 0.0, 0.4]
    # wrong: 1 (p 0.1, label success), 3 (0.99, failure), 5 (0.4, success); 2 is right; 4 unlabelled
    assert hardest_errors(labels, probs, 0.5, 10) == [3, 1, 5]
    assert hardest_errors(labels, probs, 0.5, 2) == [3, 1]


def test_sheet_shows_each_error_with_its_images_and_facts(synthetic_dataset, tmp_path):
    episodes = read_dataset(synthetic_dataset).split("test")
    probs = np.array([0.0 if e.label else 1.0 for e in episodes])  # every answer wrong, fully sure
    probs[0] = 0.4 if episodes[0].label else 0.6  # the least sure error
    out = write_error_sheet(episodes, probs, 0.5, tmp_path / "report", k=5, answers=[f"ans{i}" for i in range(8)])
    assert out["errors"] == len(episodes) and out["shown"] == 5 and episodes[0].id not in out["episodes"]
    page = (tmp_path / "report_errors.html").read_text()
    assert page.count("<tr>") == 6 and page.count("data:image/png;base64,") == 10
    first = episodes[[e.id for e in episodes].index(out["episodes"][0])]
    assert first.instruction in page and "ans" in page
    png = Image.open(tmp_path / "report_errors.png")
    assert png.size[0] >= 4 * 2 * 128 and png.size[1] >= 2 * 128  # 4 columns, 2 rows of pairs


def test_eval_sheet_from_the_cli(trained_run, synthetic_dataset, tmp_path, capsys):
    code, out, err = run(capsys, "eval", "--checkpoint", trained_run, "--data", synthetic_dataset, "--cache",
                         tmp_path / "cache", "--report", tmp_path / "r.json", "--sheet")
    assert code == 0, err
    report = json.loads((tmp_path / "r.json").read_text())
    c = report["confusion"]
    assert report["error_sheet"]["errors"] == c["fp"] + c["fn"]
    assert (tmp_path / "r_errors.html").is_file() and (tmp_path / "r_errors.png").is_file()
    assert "error sheet: the" in out
    code, _, err = run(capsys, "eval", "--checkpoint", trained_run, "--data", synthetic_dataset,
                       "--report", tmp_path / "n.json", "--sheet", "--no-labels")
    assert code == 2 and "--sheet" in err and not (tmp_path / "n.json").exists()
