import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from spom.data.layout import DatasetWriter, problems_summary, read_dataset
from spom.errors import SpomError


def _write(root, n=3, split="train", extra=None):
    rng = np.random.default_rng(0)
    with DatasetWriter(root) as w:
        for i in range(n):
            img = rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)
            w.write(f"episode{i}", split, "open the drawer", img, img, i % 2 == 0, extra)
    return root


def write_dataset(root, episodes):
    """Write read episodes (with their split) again; image files are copied as they are."""
    with DatasetWriter(root) as w:
        for ep in episodes:
            w.write(ep.id, ep.split or "test", ep.instruction, ep.before, ep.after, ep.label,
                    ep.extra, ep.frames)


def test_round_trip_keeps_extra_fields_and_bytes(tmp_path):
    src = _write(tmp_path / "a", extra={"task": "drawer-open", "failure_mode": None, "frames": [1, 2]})
    ds = read_dataset(src)
    assert ds.layout == "sp-rt-1" and list(ds.splits) == ["train"] and not ds.problems
    ep = ds.split("train")[0]
    assert ep.instruction == "open the drawer" and ep.label is True
    assert ep.extra == {"task": "drawer-open", "failure_mode": None, "frames": [1, 2]}
    write_dataset(tmp_path / "b", ds.all_episodes())
    assert json.loads((tmp_path / "b/info.json").read_text()) == json.loads((src / "info.json").read_text())
    assert (tmp_path / "b/train/episode0/0.jpg").read_bytes() == ep.before.read_bytes()


def test_reads_public_layout_with_frames_and_numeric_order(tmp_path):
    root = tmp_path / "SP-RT-1"
    info = {}
    for n in (2, 10, 1):
        d = root / "test" / f"episode{n}"
        (d / "frames").mkdir(parents=True)
        for name in ("0.jpg", "1.jpg", "frames/000.jpg", "frames/001.jpg"):
            Image.new("RGB", (8, 8), (n, 0, 0)).save(d / name)
        info[f"episode{n}"] = {"description": "pick coke can", "succeeded": False, "task": "x"}
    (root / "info.json").write_text(json.dumps(info))
    ds = read_dataset(root)
    assert [e.id for e in ds.split("test")] == ["episode1", "episode2", "episode10"]
    assert len(ds.split("test")[0].frames) == 2
    with pytest.raises(SpomError, match="no 'train' split.*found: test"):
        ds.split("train")


def test_reads_sp_hsr_layout(tmp_path):
    root = tmp_path / "SP-HSR"
    d = root / "hsr_data" / "hsr_episode0"
    d.mkdir(parents=True)
    Image.new("RGB", (8, 8)).save(d / "a.png")
    Image.new("RGB", (8, 8)).save(d / "b.png")
    (root / "hsr_info.json").write_text(json.dumps({"hsr_episode0": {"description": "x", "succeeded": True}}))
    ds = read_dataset(root)
    assert ds.layout == "sp-hsr" and ds.split("test")[0].before.name == "a.png"


def test_malformed_episodes_are_named_skipped_or_strict(tmp_path):
    root = _write(tmp_path / "d", n=5)
    info = json.loads((root / "info.json").read_text())
    (root / "train/episode0/2.jpg").write_bytes((root / "train/episode0/0.jpg").read_bytes())  # 3 images
    (root / "train/episode1/1.jpg").write_bytes(b"not a jpeg")  # corrupt
    info["episode2"]["succeeded"] = "yes"  # non-boolean label
    info["episode9"] = {"description": "x", "succeeded": True}  # entry without folder
    del info["episode3"]  # folder without entry
    (root / "info.json").write_text(json.dumps(info))
    (root / "valid").mkdir()
    (root / "test").mkdir()
    ds = read_dataset(root)
    assert [e.id for e in ds.split("train")] == ["episode4"]
    text = "\n".join(ds.problems)
    for needle in ("episode0: not exactly two images (3)", "episode1: unreadable image 1.jpg",
                   "episode2: 'succeeded' is not a boolean", "episode3: folder has no entry",
                   "episode9: entry in info.json has no episode folder"):
        assert needle in text
    assert problems_summary(ds).startswith("skipped 5 malformed episode(s)")
    with pytest.raises(SpomError, match="malformed dataset: episode0"):
        read_dataset(root, strict=True)


def test_bad_info_json_and_missing_folder(tmp_path):
    with pytest.raises(SpomError, match="dataset folder not found"):
        read_dataset(tmp_path / "nope")
    (tmp_path / "info.json").write_text("{broken")
    with pytest.raises(SpomError, match="info.json: not valid JSON"):
        read_dataset(tmp_path)
    (tmp_path / "info.json").unlink()
    with pytest.raises(SpomError, match="no info.json"):
        read_dataset(tmp_path)


def test_writer_removes_what_a_killed_build_left_and_nothing_else(tmp_path):
    root = _write(tmp_path / "d", n=2)
    (root / "train/mine").mkdir()
    (root / "train/mine/notes.txt").write_text("mine")
    # Killed twice over: after an episode's folder was renamed into place but before info.json
    # listed it, and in the middle of writing the next one (its temp folder half full).
    code = (f"import os, numpy as np\n"
            f"import spom.data.layout as layout\n"
            f"w = layout.DatasetWriter({str(root)!r})\n"
            f"w.FLUSH_EVERY_S = float('inf')\n"
            f"img = np.zeros((8, 8, 3), np.uint8)\n"
            f"w.write('episode2', 'train', 'x', img, img, True)\n"
            f"layout.save_jpeg = lambda *a: os._exit(1)\n"
            f"w.write('episode3', 'train', 'x', img, img, True)\n")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 1
    assert {"episode2", ".tmp-episode3"} <= {p.name for p in (root / "train").iterdir()}
    w = DatasetWriter(root)
    assert w.has("episode1") and not w.has("episode2")
    assert sorted(p.name for p in (root / "train").iterdir()) == ["episode0", "episode1", "mine"]
    assert (root / "train/mine/notes.txt").read_text() == "mine"
    assert [p.split(":")[0] for p in read_dataset(root).problems] == ["mine"]


def test_an_interrupt_between_an_episode_s_rename_and_its_entry_is_undone_on_the_rerun(tmp_path, monkeypatch):
    """Ctrl-C lands after the folder is in place but before info.json lists it; the flush on the
    way out must keep its note, so the rerun removes the folder and makes the episode again
    (it used to refuse: 'already exists and is not an episode of this dataset')."""
    import spom.data.layout as layout

    root = _write(tmp_path / "d", n=1)
    real = layout.replace_dir

    def renamed_then_interrupted(tmp, final):
        real(tmp, final)
        raise KeyboardInterrupt

    monkeypatch.setattr(layout, "replace_dir", renamed_then_interrupted)
    img = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(KeyboardInterrupt), DatasetWriter(root) as w:
        w.write("episode1", "train", "x", img, img, True)
    assert (root / "train/episode1").is_dir() and "episode1" not in json.loads((root / "info.json").read_text())
    monkeypatch.setattr(layout, "replace_dir", real)
    with DatasetWriter(root) as w:
        assert not w.has("episode1") and not (root / "train/episode1").exists()
        w.write("episode1", "train", "x", img, img, True)
    assert [e.id for e in read_dataset(root, strict=True).split("train")] == ["episode0", "episode1"]
    assert not (root / DatasetWriter.PENDING).exists()


def test_writer_never_writes_over_a_folder_it_did_not_write(tmp_path):
    root = _write(tmp_path / "d", n=2)
    (root / "train/episode5").mkdir()
    (root / "train/episode5/notes.txt").write_text("mine")
    img = np.zeros((8, 8, 3), np.uint8)
    with DatasetWriter(root) as w, pytest.raises(SpomError, match="episode5: already exists"):
        w.write("episode5", "train", "x", img, img, True)
    assert (root / "train/episode5/notes.txt").read_text() == "mine"


def test_dataset_holding_only_some_splits_is_not_malformed(tmp_path):
    root = _write(tmp_path / "d", n=4)
    info = json.loads((root / "info.json").read_text())
    info["episode77"] = {"description": "x", "succeeded": True}  # belongs to a split not downloaded
    (root / "info.json").write_text(json.dumps(info))
    ds = read_dataset(root, strict=True)
    assert list(ds.splits) == ["train"] and not ds.problems
