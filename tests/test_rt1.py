"""SP-RT-1 from RT-1 in RLDS: a real TFDS folder (features.json, dataset_info.json, TFRecord
shards of tf.train.Example episodes with JPEG frames) written here, built, and checked."""

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from formats import (example_bytes, frame, iter_records, jpeg, rlds_order, rt1_example, write_records,
                     write_rlds)
from spom.cli import main
from spom.data.layout import read_dataset
from spom.data.recipe import RecipeConfig, SourceEpisode, normalise_instruction, plan, split_counts
from spom.data.rlds import RLDSSource
from spom.data.rt1 import build_rt1
from spom.data.tfrecord import Example
from spom.errors import SpomError

COLORS = [(200, 40, 40), (40, 200, 40), (40, 40, 200), (200, 200, 40), (40, 200, 200), (200, 40, 200)]
TEXTS = ["Pick coke can.", "open  top drawer", "Move the apple near the sponge"]


def _episodes(n=6, seed=0):
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        steps = 3 + i % 3
        eps.append({"instruction": TEXTS[i % 3], "frames": [frame(rng, COLORS[(i + k) % 6]) for k in range(steps)],
                    "rewards": [0] * (steps - 1) + [int(i % 2 == 0)]})
    return eps


@pytest.fixture(scope="module")
def rt1(tmp_path_factory):
    root = tmp_path_factory.mktemp("rt1")
    eps = _episodes()
    write_rlds(root, eps)
    return root, rlds_order(eps)  # list index = source episode number


def _info(out):
    return json.loads((out / "info.json").read_text())


def test_tfrecord_and_example_round_trip(tmp_path):
    ex = example_bytes({"b": [b"x", b""], "f": np.array([1.5, -2], np.float32), "i": np.array([1, 0, -3])})
    write_records(tmp_path / "r.tfrecord", [ex, b"", ex])
    records = list(iter_records(tmp_path / "r.tfrecord"))
    assert [len(d) for _, d in records] == [len(ex), 0, len(ex)]
    assert records[1][0] == 12 + len(ex) + 4  # offset of the second record: 16 bytes of framing
    e = Example(records[2][1])
    assert e.bytes_list("b") == [b"x", b""] and e.count("b") == 2
    assert e.float_list("f").tolist() == [1.5, -2.0] and e.int64_list("i").tolist() == [1, 0, -3]


def test_build_labels_frames_and_card(rt1, tmp_path):
    root, eps = rt1
    out = build_rt1(root, tmp_path / "sp", config=RecipeConfig(frames=4), progress=False)
    info = _info(out)
    assert len(info) == len(eps)
    ds = read_dataset(out, strict=True)
    for ep in ds.all_episodes():
        src = eps[ep.extra["source_episode"]]
        assert ep.label == (src["rewards"][-1] == 1) and ep.extra["reward"] == src["rewards"][-1]
        assert ep.instruction == normalise_instruction(src["instruction"])
        assert ep.extra["steps"] == len(src["frames"]) and ep.extra["source_instruction"] == src["instruction"]
        # first and last frame: the episode's own JPEG bytes, and its pixels
        assert ep.before.read_bytes() == jpeg(src["frames"][0])
        assert ep.after.read_bytes() == jpeg(src["frames"][-1])
        got = np.asarray(Image.open(ep.after), dtype=float)
        assert np.abs(got - src["frames"][-1]).mean() < 6  # JPEG of a noisy frame
        assert len(ep.frames) == 4
    assert {e["description"] for e in info.values()} == {"pick coke can", "open top drawer",
                                                         "move the apple near the sponge"}
    card = json.loads((out / "card.json").read_text())
    words = [normalise_instruction(e["instruction"]).split() for e in eps]
    assert card["episodes"] == 6 and card["labels"] == {"failed": 3, "succeeded": 3}
    assert card["language"]["total_words"] == sum(map(len, words))
    assert card["language"]["vocabulary_size"] == len({w for t in words for w in t})
    assert card["language"]["mean_sentence_length"] == round(sum(map(len, words)) / 6, 4)
    assert card["name"] == "SP-RT-1" and card["source_episodes"] == 6


def test_cleansing_replaces_listed_negatives_reproducibly(rt1, tmp_path):
    root, eps = rt1
    neg = [i for i, e in enumerate(eps) if e["rewards"][-1] == 0]
    (tmp_path / "clean.txt").write_text(f"# mislabelled negatives\nepisode{neg[0]}\n{neg[1]}\n")
    cfg = RecipeConfig(cleansing=str(tmp_path / "clean.txt"), seed=3)
    info = _info(build_rt1(root, tmp_path / "a", config=cfg, progress=False))
    pool = {normalise_instruction(t) for t in TEXTS}
    for i in neg[:2]:
        entry = info[f"episode{i}"]
        original = normalise_instruction(eps[i]["instruction"])
        assert entry["description"] in pool - {original}
        assert entry["succeeded"] is False and entry["failure_mode"] == "instruction_swap"
    assert info[f"episode{neg[2]}"]["description"] == normalise_instruction(eps[neg[2]]["instruction"])
    assert _info(build_rt1(root, tmp_path / "b", config=cfg, progress=False)) == info
    assert json.loads((tmp_path / "a/card.json").read_text())["cleansed_episodes"] == 2

    pos = next(i for i, e in enumerate(eps) if e["rewards"][-1] == 1)
    (tmp_path / "bad.txt").write_text(f"{pos}\n")
    with pytest.raises(SpomError, match=rf"bad.txt line 1: episode {pos} is labelled successful"):
        build_rt1(root, tmp_path / "c", config=RecipeConfig(cleansing=str(tmp_path / "bad.txt")),
                  progress=False)
    (tmp_path / "bad.txt").write_text("99\n")
    with pytest.raises(SpomError, match="line 1: episode 99 is not in the source"):
        build_rt1(root, tmp_path / "d", config=RecipeConfig(cleansing=str(tmp_path / "bad.txt")),
                  progress=False)


def test_split_sizes_and_caps():
    assert split_counts(13_915) == (11_915, 1_000, 1_000)
    assert split_counts(1_391) == (1_191, 100, 100)
    assert split_counts(100, (8, 1, 1)) == (80, 10, 10)
    rng = np.random.default_rng(0)
    eps = [SourceEpisode(i, f"task {i % 7}", bool(rng.random() < 0.7), None, 5) for i in range(2000)]
    p = plan(eps, RecipeConfig(max_episodes=1391, max_positives=1000), set())
    assert len(p) == 1391 and sum(x.ep.label for x in p) == 1000
    assert [sum(x.split == s for x in p) for s in ("train", "valid", "test")] == [1191, 100, 100]
    assert len({x.name for x in p}) == 1391
    assert plan(eps, RecipeConfig(max_episodes=1391, max_positives=1000), set()) == p  # seeded
    other = plan(eps, RecipeConfig(max_episodes=1391, max_positives=1000, seed=1), set())
    assert {x.name for x in other} != {x.name for x in p}
    assert len(plan(eps, RecipeConfig(max_positives=10), set())) == 10 + sum(not e.label for e in eps)


def test_resume_after_interruption_gives_the_same_dataset(rt1, tmp_path, monkeypatch):
    root, _ = rt1
    cfg = RecipeConfig(frames=3, seed=1)
    whole = _info(build_rt1(root, tmp_path / "whole", config=cfg, progress=False))
    real = RLDSSource.frames
    calls = []

    def dies_on_the_fourth(self, ep, picks):
        calls.append(ep.index)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(self, ep, picks)

    monkeypatch.setattr(RLDSSource, "frames", dies_on_the_fourth)
    with pytest.raises(KeyboardInterrupt):
        build_rt1(root, tmp_path / "part", config=cfg, progress=False)
    part = read_dataset(tmp_path / "part", strict=True)  # valid: three whole episodes
    assert len(part.all_episodes()) == 3
    monkeypatch.setattr(RLDSSource, "frames", real)
    monkeypatch.setattr(RLDSSource, "scan", lambda self: pytest.fail("resume rescanned the source"))
    assert _info(build_rt1(root, tmp_path / "part", config=cfg, progress=False)) == whole
    with pytest.raises(SpomError, match="another build"):
        build_rt1(root, tmp_path / "part", config=RecipeConfig(seed=2), progress=False)


def _corrupt_copy(rt1, tmp_path, edit):
    root, _ = rt1
    src = tmp_path / "src"
    shutil.copytree(root, src)
    shard = next((src / "fractal20220817_data/0.1.0").glob("*-00001-of-00002"))
    edit(shard)
    return src, shard


def error_line(stderr: str) -> str:
    """The one error line (progress bars also go to stderr)."""
    lines = [ln for ln in stderr.replace("\r", "\n").splitlines() if ln.startswith("spom:")]
    assert len(lines) == 1, stderr
    return lines[0]


def _run_cli(src, out, capsys):
    code = main(["data", "rt1", "--source", str(src), "--format", "rlds", "--out", str(out)])
    return code, error_line(capsys.readouterr().err)


@pytest.mark.parametrize("damage, message", [
    (lambda b: b[:-100], r"episode 5 \(record 2\): truncated record"),
    (lambda b: b[:40] + bytes([b[40] ^ 0xFF]) + b[41:], r"episode 3 \(record 0\): bad CRC of the record data"),
    (lambda b: bytes([b[0] ^ 0x01]) + b[1:], r"episode 3 \(record 0\): bad CRC of the record length"),
    (lambda b: b + b"\x00" * 5, r"episode 6 \(record 3\): truncated record header \(5 of 12 bytes\)"),
])
def test_corrupt_shards_are_one_clear_line(rt1, tmp_path, capsys, damage, message):
    src, shard = _corrupt_copy(rt1, tmp_path, lambda p: p.write_bytes(damage(p.read_bytes())))
    code, err = _run_cli(src, tmp_path / "out", capsys)
    assert code == 2 and err.startswith("spom: error: ") and shard.name in err
    assert __import__("re").search(message, err), err
    read_dataset(tmp_path / "out", strict=True)  # the output folder is still a valid dataset


def test_unreadable_frame_stops_with_the_episode_named_and_whole_episodes_kept(rt1, tmp_path, capsys):
    root, eps = rt1
    ex = Example(rt1_example(eps[4]))
    images = ex.bytes_list("steps/observation/image")
    images[-1] = images[-1][: len(images[-1]) // 3]  # a truncated JPEG as the last frame
    src = tmp_path / "src"
    shutil.copytree(root, src)
    shard = next((src / "fractal20220817_data/0.1.0").glob("*-00001-of-00002"))
    records = [d for _, d in iter_records(shard)]
    fields = {k: (ex.bytes_list(k) if ex.kind(k) == "bytes" else
                  ex.float_list(k) if ex.kind(k) == "float" else ex.int64_list(k)) for k in ex.keys()}
    fields["steps/observation/image"] = images
    records[1] = example_bytes(fields)  # source episode 4 is record 1 of shard 1
    write_records(shard, records)
    code, err = _run_cli(src, tmp_path / "out", capsys)
    assert code == 2
    assert f"{shard.name}: episode 4 (record 1): step {len(images) - 1} image is not readable" in err
    ds = read_dataset(tmp_path / "out", strict=True)
    assert sorted(e.extra["source_episode"] for e in ds.all_episodes()) == [0, 1, 2, 3]


def test_missing_feature_and_missing_shards(rt1, tmp_path, capsys):
    root, _ = rt1
    src = tmp_path / "src"
    shutil.copytree(root, src)
    folder = src / "fractal20220817_data/0.1.0"
    features = json.loads((folder / "features.json").read_text())
    del features["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]["features"]["reward"]
    (folder / "features.json").write_text(json.dumps(features))
    code, err = _run_cli(src, tmp_path / "out", capsys)
    assert code == 2 and "features.json: no feature 'steps/reward'" in err
    next(folder.glob("*-00001-of-00002")).unlink()
    code, err = _run_cli(src, tmp_path / "out", capsys)
    assert code == 2 and "incomplete shard set" in err


def test_cli_options_caps_splits_and_frames(rt1, tmp_path, capsys):
    root, _ = rt1
    code = main(["data", "rt1", "--source", str(root), "--out", str(tmp_path / "o"), "--frames", "16",
                 "--max-episodes", "4", "--max-positives", "2", "--split-sizes", "2", "1", "1", "--seed", "5"])
    assert code == 0 and "card.json" in capsys.readouterr().out
    ds = read_dataset(tmp_path / "o", strict=True)
    assert [len(ds.split(s)) for s in ("train", "valid", "test")] == [2, 1, 1]
    assert sum(e.label for e in ds.all_episodes()) == 2
    assert all(len(e.frames) == 16 for e in ds.all_episodes())
    card = json.loads((tmp_path / "o/card.json").read_text())
    assert card["build"]["max_positives"] == 2 and card["splits"]["valid"]["episodes"] == 1
