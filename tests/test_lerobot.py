"""LeRobot datasets (v2.1 and v3.0: parquet frames + mp4 per camera, encoded here) as a source."""

import json

import numpy as np
import pytest
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from formats import frame, write_lerobot
from spom.cli import main
from spom.data.layout import read_dataset
from test_rt1 import error_line

CAMERA = "observation.images.image"
COLORS = [(220, 30, 30), (30, 220, 30), (30, 30, 220), (220, 220, 30), (30, 220, 220), (220, 30, 220)]


def _episodes(n=5):
    rng = np.random.default_rng(1)
    eps = []
    for i in range(n):
        steps = 6 + i  # longer than the 4-frame keyframe interval: seeking matters
        eps.append({"instruction": ["Pick coke can.", "close the Drawer"][i % 2],
                    "frames": [frame(rng, COLORS[(i + k) % 6], 48, 64) for k in range(steps)],
                    "rewards": [0] * (steps - 1) + [int(i != 1)]})
    return eps


@pytest.fixture(scope="module", params=["v2.1", "v3.0"])
def lerobot(request, tmp_path_factory):
    eps = _episodes()
    root = write_lerobot(tmp_path_factory.mktemp("lr") / "ds", eps, version=request.param)
    return root, eps


def _build(capsys, *args):
    code = main(["data", *args])
    err = capsys.readouterr().err
    return code, (error_line(err) if code else err)


def _closest(img: np.ndarray, candidates) -> int:
    return int(np.argmin([np.abs(img.astype(float) - c).mean() for c in candidates]))


def test_labels_tasks_and_decoded_frames(lerobot, tmp_path, capsys):
    root, eps = lerobot
    code, _ = _build(capsys, "lerobot", "--source", str(root), "--camera", CAMERA,
                     "--out", str(tmp_path / "out"), "--frames", "3")
    assert code == 0
    ds = read_dataset(tmp_path / "out", strict=True)
    assert len(ds.all_episodes()) == len(eps)
    for ep in ds.all_episodes():
        i = ep.extra["source_episode"]
        src = eps[i]
        assert ep.label is (i != 1) and ep.extra["reward"] == float(i != 1)
        assert ep.instruction == src["instruction"].lower().rstrip(".")
        assert ep.extra["steps"] == len(src["frames"])
        all_frames = [f for e in eps for f in e["frames"]]
        first = sum(len(e["frames"]) for e in eps[:i])
        # the exact frames, out of every frame of the dataset (v3 packs all episodes in one video)
        before, after = (np.asarray(Image.open(p)) for p in (ep.before, ep.after))
        assert _closest(before, all_frames) == first
        assert _closest(after, all_frames) == first + len(src["frames"]) - 1
        assert np.abs(after.astype(float) - src["frames"][-1]).mean() < 8  # video + JPEG loss
        mid = np.asarray(Image.open(ep.frames[1]))
        assert _closest(mid, all_frames) == first + round((len(src["frames"]) - 1) / 2)
    card = json.loads((tmp_path / "out/card.json").read_text())
    assert card["source"] == "lerobot" and card["labels"] == {"failed": 1, "succeeded": 4}


def test_rt1_from_its_lerobot_port(lerobot, tmp_path, capsys):
    root, eps = lerobot
    code, _ = _build(capsys, "rt1", "--format", "lerobot", "--source", str(root), "--out", str(tmp_path / "o"))
    assert code == 0
    info = json.loads((tmp_path / "o/info.json").read_text())
    assert {e["source"] for e in info.values()} == {"rt1-lerobot"}
    assert sum(e["succeeded"] for e in info.values()) == 4


def test_episode_level_success_field_and_no_signal(tmp_path, capsys):
    eps = _episodes(3)
    root = write_lerobot(tmp_path / "ep", eps, reward_column=None, success_field="success")
    code, _ = _build(capsys, "lerobot", "--source", str(root), "--camera", CAMERA, "--out", str(tmp_path / "o"))
    assert code == 0
    info = json.loads((tmp_path / "o/info.json").read_text())
    assert [info[f"episode{i}"]["succeeded"] for i in range(3)] == [True, False, True]

    bare = write_lerobot(tmp_path / "bare", eps, reward_column=None)
    code, err = _build(capsys, "lerobot", "--source", str(bare), "--camera", CAMERA, "--out", str(tmp_path / "o2"))
    assert code == 2 and "no success signal: looked for frame columns next.success" in err
    assert "episode fields success, succeeded" in err and "--success-column" in err
    code, err = _build(capsys, "lerobot", "--source", str(bare), "--camera", CAMERA, "--out",
                       str(tmp_path / "o2"), "--success-column", "next.win")
    assert code == 2 and "unknown success column 'next.win'" in err
    code, err = _build(capsys, "lerobot", "--source", str(bare), "--camera", "observation.images.top",
                       "--out", str(tmp_path / "o2"))
    assert code == 2 and "no camera 'observation.images.top' (cameras: observation.images.image)" in err


def test_non_boolean_success_names_file_and_episode(tmp_path, capsys):
    root = write_lerobot(tmp_path / "ds", _episodes(3))
    path = root / "data/chunk-000/episode_000002.parquet"
    table = pq.read_table(path).to_pydict()
    table["next.reward"][-1] = 0.5
    pq.write_table(pa.table(table), path)
    code, err = _build(capsys, "lerobot", "--source", str(root), "--camera", CAMERA, "--out", str(tmp_path / "o"))
    assert code == 2
    assert f"{path}: episode 2: 'next.reward' at the last frame is 0.5, not a boolean or 0/1" in err
    read_dataset(tmp_path / "o", strict=True)


def test_missing_video_stops_with_whole_episodes_kept(tmp_path, capsys):
    root = write_lerobot(tmp_path / "ds", _episodes(4))
    video = root / f"videos/chunk-000/{CAMERA}/episode_000002.mp4"
    kept = video.read_bytes()
    video.unlink()
    code, err = _build(capsys, "lerobot", "--source", str(root), "--camera", CAMERA, "--out", str(tmp_path / "o"))
    assert code == 2 and f"{video}: video file not found (episode 2, camera {CAMERA})" in err
    ds = read_dataset(tmp_path / "o", strict=True)
    assert sorted(e.extra["source_episode"] for e in ds.all_episodes()) == [0, 1]
    video.write_bytes(kept)  # the build continues where it stopped
    code, _ = _build(capsys, "lerobot", "--source", str(root), "--camera", CAMERA, "--out", str(tmp_path / "o"))
    assert code == 0 and len(read_dataset(tmp_path / "o", strict=True).all_episodes()) == 4


def test_image_camera_frames_come_from_the_parquet_rows(tmp_path, capsys):
    eps = _episodes(3)
    root = write_lerobot(tmp_path / "img", eps, images_in_parquet=True)
    assert not (root / "videos").exists()
    code, _ = _build(capsys, "lerobot", "--source", str(root), "--camera", CAMERA, "--out", str(tmp_path / "o"))
    assert code == 0
    for ep in read_dataset(tmp_path / "o", strict=True).all_episodes():
        src = eps[ep.extra["source_episode"]]
        assert ep.before.suffix == ".png"  # the stored bytes, kept as they are: lossless
        assert (np.asarray(Image.open(ep.before)) == src["frames"][0]).all()
        assert (np.asarray(Image.open(ep.after)) == src["frames"][-1]).all()
