"""Data safety as a user sees it: spom deletes only what it wrote, never overwrites what a
command reads, never changes a label silently, and refuses bad images with one line (exit 2)
instead of a traceback, a hang or running out of memory."""

import argparse
import json
import os
import shutil
import threading

import numpy as np
import pytest
from PIL import Image

from conftest import run, write_synthetic
from spom.data.images import image_error, load_rgb
from spom.data.layout import DatasetWriter, read_dataset
from spom.errors import SpomError
from test_rt1 import error_line


def _refused(code, err, *needles):
    line = error_line(err)
    assert code == 2 and all(n in line for n in needles), err


def _tree(root):
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else None for p in root.rglob("*")}


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


@pytest.fixture
def shots(tmp_path):
    folder = tmp_path / "shots"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(folder / f"{i}.jpg")
    return folder


def _manifest(path, rows, header="instruction,before,after,label"):
    path.write_text(header + "\n" + "".join(r + "\n" for r in rows))
    return path


@pytest.fixture
def ok_csv(shots):
    return _manifest(shots.parent / "ok.csv", ["open the drawer,shots/0.jpg,shots/1.jpg,1",
                                               "close the drawer,shots/2.jpg,shots/3.jpg,0"])


def _import(capsys, manifest, out):
    return run(capsys, "data", "import", "--manifest", manifest, "--out", out)


def _mine(out):
    (out / "test" / "mine").mkdir(parents=True)
    (out / "test" / "mine" / "notes.txt").write_text("mine")


# 1. User data deleted

def test_import_into_a_folder_that_is_not_a_spom_build_is_refused_untouched(ok_csv, tmp_path, capsys):
    out = tmp_path / "v"
    _mine(out)
    before = _tree(out)
    code, _, err = _import(capsys, ok_csv, out)
    _refused(code, err, str(out), "not empty")
    assert _tree(out) == before


def test_rerun_keeps_folders_spom_did_not_write(ok_csv, tmp_path, capsys):
    out = tmp_path / "v"
    assert _import(capsys, ok_csv, out)[0] == 0
    _mine(out)
    code, _, err = _import(capsys, ok_csv, out)
    assert code == 0, err
    assert (out / "test/mine/notes.txt").read_text() == "mine"
    assert len(read_dataset(out).all_episodes()) == 2


def test_a_refused_build_deletes_nothing(ok_csv, shots, tmp_path, capsys):
    out = tmp_path / "v"
    assert _import(capsys, ok_csv, out)[0] == 0
    _mine(out)
    before = _tree(out)
    other = _manifest(shots.parent / "other.csv", ["push it,shots/1.jpg,shots/0.jpg,1"])
    code, _, err = _import(capsys, other, out)
    _refused(code, err, "holds another import")
    code, _, err = run(capsys, "data", "metaworld", "--out", out, "--episodes", 1)
    _refused(code, err, "another build")
    assert _tree(out) == before


def test_metaworld_refuses_a_folder_that_is_not_a_spom_build(tmp_path, capsys):
    out = tmp_path / "v"
    _mine(out)
    before = _tree(out)
    code, _, err = run(capsys, "data", "metaworld", "--out", out, "--episodes", 1)
    _refused(code, err, str(out), "not empty")
    assert _tree(out) == before


# 2. --out an existing file

@pytest.mark.parametrize("command", ["import", "metaworld"])
def test_out_that_is_a_file_is_one_line(ok_csv, tmp_path, capsys, command):
    f = tmp_path / "f.txt"
    f.write_text("keep")
    args = ["--manifest", ok_csv] if command == "import" else ["--episodes", 1]
    code, _, err = run(capsys, "data", command, *args, "--out", f)
    _refused(code, err, str(f), "is a file")
    assert f.read_text() == "keep"


# 3. Outputs never overwrite inputs

def test_eval_never_overwrites_its_inputs(trained_run, synthetic_dataset, tmp_path, capsys):
    data = tmp_path / "d"
    shutil.copytree(synthetic_dataset, data)
    ckpt = tmp_path / "ckpt"
    shutil.copytree(trained_run / "checkpoint", ckpt)
    kept = {**_tree(data), **_tree(ckpt)}
    for report in (data / "info.json", data / "eval.json", ckpt / "config.json"):
        code, _, err = run(capsys, "eval", "--checkpoint", ckpt, "--data", data, "--report", report,
                           "--cache", tmp_path / "c", "--device", "cpu")
        _refused(code, err, str(report))
    assert {**_tree(data), **_tree(ckpt)} == kept


def test_video_never_overwrites_its_inputs(trained_run, test_episode, tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    shutil.copy(test_episode.before, frames / "000.jpg")
    shutil.copy(test_episode.after, frames / "001.jpg")
    before = tmp_path / "shot.png"
    Image.open(test_episode.before).save(before)
    kept = {**_tree(frames), "shot.png": before.read_bytes()}
    # shot.json's plot is shot.png (the --before image); a plot in frames/ would be a frame next time
    for out in (tmp_path / "shot.json", frames / "000.jpg", frames / "r.json"):
        code, _, err = run(capsys, "video", "--checkpoint", trained_run, "--instruction", test_episode.instruction,
                           "--frames", frames, "--before", before, "--out", out, "--device", "cpu")
        _refused(code, err, str(out))
    assert {**_tree(frames), "shot.png": before.read_bytes()} == kept


def test_train_never_writes_into_its_dataset(synthetic_dataset, tmp_path, capsys):
    data = tmp_path / "d"
    shutil.copytree(synthetic_dataset, data)
    kept = _tree(data)
    code, _, err = run(capsys, "train", "--data", data, "--out", data, "--epochs", 1,
                       "--cache", tmp_path / "c", "--device", "cpu")
    _refused(code, err, str(data))
    assert _tree(data) == kept


# 4. Labels changed silently

@pytest.mark.parametrize("column, value", [("succeeded", "false"), ("description", "push the button"),
                                           ("manifest_line", "7")])
def test_a_column_named_like_an_episode_field_is_refused(shots, tmp_path, capsys, column, value):
    csv = _manifest(shots.parent / "runs.csv", [f"open the drawer,shots/0.jpg,shots/1.jpg,1,{value}"],
                    f"instruction,before,after,label,{column}")
    jsonl = shots.parent / "runs.jsonl"
    jsonl.write_text(json.dumps({"instruction": "open the drawer", "before": "shots/0.jpg",
                                 "after": "shots/1.jpg", "label": True, column: value}) + "\n")
    for manifest in (csv, jsonl):
        code, _, err = _import(capsys, manifest, tmp_path / "out")
        _refused(code, err, manifest.name, f"'{column}'")
        assert not (tmp_path / "out").exists()


def test_writer_refuses_extra_fields_that_would_replace_the_label(tmp_path):
    img = np.zeros((8, 8, 3), np.uint8)
    with DatasetWriter(tmp_path / "d") as w, pytest.raises(SpomError, match="succeeded"):
        w.write("episode0", "test", "open it", img, img, True, {"succeeded": "false"})


# 5. Truncated images

def test_truncated_jpeg_in_a_manifest_is_refused(shots, tmp_path, capsys):
    _truncate(shots / "1.jpg")
    manifest = _manifest(shots.parent / "runs.csv", ["open the drawer,shots/0.jpg,shots/1.jpg,1"])
    code, _, err = _import(capsys, manifest, tmp_path / "out")
    _refused(code, err, "runs.csv line 2 (after)", "1.jpg", "image file is truncated")
    assert not (tmp_path / "out").exists()


def test_truncated_image_is_skipped_like_other_malformed_episodes(trained_run, synthetic_dataset, tmp_path,
                                                                   capsys):
    data = tmp_path / "d"
    shutil.copytree(synthetic_dataset, data)
    ep = read_dataset(data).split("test")[0]
    _truncate(ep.after)
    ds = read_dataset(data)
    assert len(ds.problems) == 1 and ds.problems[0].startswith(f"{ep.id}: unreadable image 1.jpg")
    assert "image file is truncated" in ds.problems[0]
    code, _, err = run(capsys, "eval", "--checkpoint", trained_run, "--data", data, "--report", tmp_path / "r.json",
                       "--cache", tmp_path / "c", "--device", "cpu")
    assert code == 0 and "skipped 1 malformed episode(s): 1 unreadable image" in err, err
    assert json.loads((tmp_path / "r.json").read_text())["n"] == 7


# 6. Images only from regular files, within limits

def _within(seconds, fn, *args):
    """fn(*args), failing instead of hanging (a FIFO blocks whoever opens it)."""
    result = {}

    def call():
        try:
            result["value"] = fn(*args)
        except BaseException as e:
            result["error"] = e

    t = threading.Thread(target=call, daemon=True)
    t.start()
    t.join(seconds)
    if t.is_alive():
        pytest.fail(f"{fn.__name__}{args} hung")
    if "error" in result:
        raise result["error"]
    return result["value"]


@pytest.fixture
def odd_files(tmp_path):
    zero = tmp_path / "0.jpg"
    zero.symlink_to("/dev/zero")
    fifo = tmp_path / "1.jpg"
    os.mkfifo(fifo)
    big = tmp_path / "2.jpg"
    with open(big, "wb") as f:
        f.truncate(300 * 2**20)  # sparse: costs no disk
    return [(zero, "not a regular file"), (fifo, "not a regular file"), (big, "larger than the 256 MB limit")]


def test_images_are_read_only_from_regular_files_within_a_size_limit(odd_files):
    for path, words in odd_files:
        with pytest.raises(SpomError, match=words) as e:
            _within(10, load_rgb, path)
        assert str(path) in str(e.value)
        assert words in _within(10, image_error, path)


def test_episodes_and_manifest_rows_with_odd_files_are_refused(odd_files, tmp_path, capsys):
    root = write_synthetic(tmp_path / "d", counts=(("test", 3),))
    for i, (path, _) in enumerate(odd_files):
        target = root / "test" / f"episode{i}" / "0.jpg"
        target.unlink()
        os.replace(path, target)  # moves the link, the FIFO, the sparse file
    ds = _within(30, read_dataset, root)
    assert [p.split(" (")[0] for p in ds.problems] == [f"episode{i}: unreadable image 0.jpg" for i in range(3)]
    assert [why in p for p, (_, why) in zip(ds.problems, odd_files)] == [True] * 3
    good = root / "test/episode0/1.jpg"
    for i, (_, why) in enumerate(odd_files):
        manifest = _manifest(tmp_path / "runs.csv", [f"open it,{root}/test/episode{i}/0.jpg,{good},1"])
        code, _, err = _within(30, _import, capsys, manifest, tmp_path / "out")
        _refused(code, err, "runs.csv line 2 (before)", "0.jpg", why)


def test_float_arrays_outside_0_1_are_refused_not_clipped():
    with pytest.raises(SpomError, match=r"before: float images must be in \[0, 1\] \(got max 255.0; "
                                        r"pass uint8 for 0-255\)"):
        load_rgb(np.full((4, 4, 3), 255.0), "before")
    assert (load_rgb(np.full((4, 4, 3), 0.5)) == 128).all()


# 7. Every option says what it does, and its default

def _subparser(*path):
    from spom.cli import build_parser

    p = build_parser()
    for name in path:
        p = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction)).choices[name]
    return p


@pytest.mark.parametrize("path", [("data", "metaworld"), ("data", "rt1"), ("data", "lerobot"), ("data", "import"),
                                  ("eval",), ("video",), ("train",), ("narrate",), ("predict",), ("serve",),
                                  ("demo",), ("push",)], ids=" ".join)
def test_every_option_has_help_and_shows_its_default(path):
    p = _subparser(*path)
    p.format_help()  # every %(default)s formats
    for a in p._actions:
        if not a.option_strings or a.option_strings == ["-h", "--help"]:
            continue
        assert a.help, f"{' '.join(path)} {a.option_strings[0]}: no help"
        if not a.required and a.default not in (None, False, [], argparse.SUPPRESS):
            assert "default" in a.help, f"{' '.join(path)} {a.option_strings[0]}: default {a.default!r} not shown"
