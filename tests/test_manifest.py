"""A user's own data from a CSV / JSON-lines manifest, through `spom data import`."""

import json

import numpy as np
import pytest
from PIL import Image

from spom.cli import main
from spom.data.layout import read_dataset
from test_rt1 import error_line


@pytest.fixture
def images(tmp_path):
    folder = tmp_path / "robot" / "shots"
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(4):
        Image.fromarray(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)).save(folder / f"{i}.png")
    return folder


def _run(capsys, *argv):
    code = main(["data", "import", *map(str, argv)])
    err = capsys.readouterr().err
    return code, (error_line(err) if code else err)


def test_csv_with_labels_splits_and_extra_columns(images, tmp_path, capsys):
    manifest = images.parent / "runs.csv"
    manifest.write_text("instruction,before,after,label,split,task,operator\n"
                        "Open the drawer,shots/0.png,shots/1.png,true,train,drawer-open,ann\n"
                        f"close the drawer,{images / '2.png'},shots/3.png,0,valid,drawer-close,\n"
                        "open the drawer,shots/1.png,shots/0.png,no,,drawer-open,bob\n")
    code, _ = _run(capsys, "--manifest", manifest, "--out", tmp_path / "out")
    assert code == 0
    ds = read_dataset(tmp_path / "out", strict=True)
    eps = {e.id: e for e in ds.all_episodes()}
    assert [(eps[f"episode{i}"].split, eps[f"episode{i}"].label) for i in range(3)] == \
        [("train", True), ("valid", False), ("test", False)]
    assert eps["episode0"].instruction == "Open the drawer"
    assert eps["episode0"].extra == {"task": "drawer-open", "operator": "ann", "manifest_line": 2}
    assert "operator" not in eps["episode1"].extra  # empty cells are not kept
    assert eps["episode1"].before.read_bytes() == (images / "2.png").read_bytes()
    card = json.loads((tmp_path / "out/card.json").read_text())
    assert card["tasks"] == {"drawer-close": 1, "drawer-open": 2} and card["source"] == "manifest"


def test_unlabelled_jsonl_is_for_predictions_only(images, tmp_path, capsys, trained_run):
    manifest = tmp_path / "m.jsonl"
    rows = [{"instruction": "open the drawer", "before": str(images / f"{i}.png"),
             "after": str(images / f"{i + 1}.png"), "camera": "head"} for i in range(3)]
    manifest.write_text("".join(json.dumps(r) + "\n" for r in rows))
    code, _ = _run(capsys, "--manifest", manifest, "--out", tmp_path / "u", "--link")
    assert code == 0
    ep = read_dataset(tmp_path / "u", strict=True).split("test")[0]
    assert ep.label is None and ep.extra["camera"] == "head"
    assert ep.before.is_symlink() and ep.before.resolve() == (images / "0.png").resolve()
    base = ["eval", "--checkpoint", trained_run, "--data", tmp_path / "u", "--report", tmp_path / "p.json",
            "--cache", tmp_path / "c"]
    assert main([str(a) for a in base]) == 2
    assert "has no label" in capsys.readouterr().err
    assert main([str(a) for a in base + ["--no-labels"]]) == 0
    assert len(json.loads((tmp_path / "p.json").read_text())["predictions"]) == 3


@pytest.mark.parametrize("row, message", [
    ("open it,shots/0.png,shots/1.png,maybe", "runs.csv line 2: label 'maybe' is not a boolean"),
    ("open it,shots/0.png,shots/9.png,1", "runs.csv line 2 (after): image file not found"),
    (",shots/0.png,shots/1.png,1", "runs.csv line 2: empty instruction"),
])
def test_bad_rows_are_one_line_and_write_nothing(images, tmp_path, capsys, row, message):
    manifest = images.parent / "runs.csv"
    manifest.write_text(f"instruction,before,after,label\n{row}\n")
    code, err = _run(capsys, "--manifest", manifest, "--out", tmp_path / "out")
    assert code == 2 and message in err
    assert not (tmp_path / "out").exists()


def test_missing_column(images, tmp_path, capsys):
    manifest = images.parent / "runs.csv"
    manifest.write_text("instruction,before_image,after,label\nx,shots/0.png,shots/1.png,1\n")
    code, err = _run(capsys, "--manifest", manifest, "--out", tmp_path / "out")
    assert code == 2 and "runs.csv: no column before (header: instruction, before_image, after, label)" in err


def test_training_refuses_unlabelled_rows(images, tmp_path, capsys):
    manifest = tmp_path / "m.jsonl"
    rows = [{"instruction": "open the drawer", "before": str(images / "0.png"), "after": str(images / "1.png"),
             "split": split, "label": label} for split, label in (("train", True), ("train", None), ("valid", 0))]
    manifest.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert _run(capsys, "--manifest", manifest, "--out", tmp_path / "d")[0] == 0
    code = main(["train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "run")])
    err = error_line(capsys.readouterr().err)
    assert code == 2 and "train episode episode1 has no label" in err
