"""The dataset-scale passes in one process: `spom features` fills the cache train reads (train
then computes nothing), `--shard` slices cover each episode once and together are the single
pass, `spom label` rows are `spom eval --no-labels`'s predictions, and a label run killed
(SIGKILL) at any point, then rerun, ends byte-identical to one never interrupted."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import run, write_synthetic
from spom.data.layout import read_dataset
from spom.device import available_devices
from spom.errors import SpomError
from spom.features.cache import FeatureCache, image_key, text_key
from spom.passes.shard import parse_shard, shard_range

DEVICES = available_devices()
SMALL = ["--set", "decoder.d_model=32", "--set", "decoder.n_heads=2"]


def entries(cache) -> dict[str, bytes]:
    """Every feature cache entry (relative path → bytes); narratives and temp files left out."""
    root = Path(cache)
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*.npz"))}


def n_entries(cache) -> int:
    return sum(1 for _ in Path(cache).rglob("*.npz"))


def counts_line(out: str, name: str) -> str:
    return next(line for line in out.splitlines() if line.startswith(f"{name}: ") or
                line.startswith(f"features {name}: "))


def test_shards_cover_every_chunk_exactly_once():
    for n_chunks in range(0, 23):
        for count in range(1, 9):
            shards = [shard_range(n_chunks, i, count) for i in range(count)]
            assert [k for s in shards for k in s] == list(range(n_chunks))  # each once, in order
            assert max(map(len, shards)) - min(map(len, shards)) <= 1
    assert parse_shard("2/8") == (2, 8) and parse_shard(None) == (0, 1)
    for bad, why in (("4/4", "need 0 <= I < N"), ("0/0", "need 0 <= I < N"), ("-1/4", "expected I/N"),
                     ("a/b", "expected I/N"), ("3", "expected I/N")):
        with pytest.raises(SpomError, match=why):
            parse_shard(bad)


def test_features_fill_the_cache_so_train_computes_nothing(synthetic_dataset, tmp_path, capsys):
    cache = tmp_path / "cache"
    code, out, err = run(capsys, "features", "--data", synthetic_dataset, "--cache", cache, "--frames",
                         "--report", tmp_path / "features.json", "--device", "cpu")
    assert code == 0, err
    report = json.loads((tmp_path / "features.json").read_text())
    assert report["episodes"] == 40 and set(report["backbones"]) == {"efficientnet-lite0-stage3", "minilm-l6"}
    images = report["backbones"]["efficientnet-lite0-stage3"]
    # a failure's after image is its before image: one entry for both (content-hashed)
    assert images["computed"] > 0 and images["cached"] == 0 and report["backbones"]["minilm-l6"]["computed"] == 4
    computed = images["computed"]
    assert counts_line(out, "efficientnet-lite0-stage3") == f"efficientnet-lite0-stage3: {computed} computed, 0 already cached"
    written = entries(cache)

    code, out, err = run(capsys, "features", "--data", synthetic_dataset, "--cache", cache, "--frames",
                         "--device", "cpu")
    assert code == 0, err
    assert counts_line(out, "efficientnet-lite0-stage3") == f"efficientnet-lite0-stage3: 0 computed, {computed} already cached"

    code, out, err = run(capsys, "train", "--data", synthetic_dataset, "--cache", cache, "--out", tmp_path / "run",
                         "--epochs", "1", *SMALL, "--device", "cpu")
    assert code == 0, err
    assert ", 0 computed" in next(line for line in out.splitlines() if line.startswith("features: ")), out
    assert entries(cache) == written  # nothing new: not the frames of the stream choice either

    # what train's own extraction gives, to float16 rounding (its batches differ)
    from spom.backbones import create_backbone
    from spom.features.extract import cache_id, encode_cached

    eps = read_dataset(synthetic_dataset).split("valid")
    bb = create_backbone("efficientnet-lite0-stage3")
    fresh = encode_cached(bb, [e.after for e in eps], None, progress=False)
    stored = FeatureCache(cache)
    for e, want in zip(eps, fresh):
        got = stored.get(cache_id(bb), image_key(e.after))
        for name in want:
            np.testing.assert_allclose(got[name].astype(np.float32), want[name].astype(np.float32),
                                       rtol=4e-3, atol=4e-3)


@pytest.mark.parametrize("device", DEVICES)
def test_shard_passes_together_are_the_single_pass(trained_run, synthetic_dataset, tmp_path, capsys, device):
    single, sharded = tmp_path / "single", tmp_path / "sharded"
    common = ["--data", synthetic_dataset, "--batch", "8", "--device", device]
    assert run(capsys, "features", *common, "--cache", single)[0] == 0
    episodes = {}
    for i in range(3):
        code, out, err = run(capsys, "features", *common, "--cache", sharded, "--shard", f"{i}/3")
        assert code == 0, err
        episodes[i] = int(out.split("features of ")[1].split()[0])
    assert sum(episodes.values()) == 40 and entries(sharded) == entries(single)  # the same bytes

    labels = common + ["--checkpoint", trained_run, "--cache", single]
    code, _, err = run(capsys, "label", *labels, "--out", tmp_path / "all.jsonl")
    assert code == 0, err
    parts = []
    for i in range(7):  # 5 chunks of 8: two shards hold none, and write an empty file
        code, out, err = run(capsys, "label", *labels, "--shard", f"{i}/7", "--out", tmp_path / f"s{i}.jsonl")
        assert code == 0, err
        parts.append((tmp_path / f"s{i}.jsonl").read_bytes())
    assert b"".join(parts) == (tmp_path / "all.jsonl").read_bytes()
    ids = [json.loads(line)["episode"] for line in b"".join(parts).decode().splitlines()]
    assert len(ids) == len(set(ids)) == 40


@pytest.mark.parametrize("device", DEVICES)
def test_label_rows_are_the_eval_predictions(trained_run, synthetic_dataset, tmp_path, capsys, device):
    cache = tmp_path / "cache"
    code, out, err = run(capsys, "label", "--checkpoint", trained_run, "--data", synthetic_dataset, "--cache", cache,
                         "--out", tmp_path / "labels.jsonl", "--operating-point", "accuracy", "--device", device)
    assert code == 0, err
    assert "labelled 40 episodes" in out
    rows = [json.loads(line) for line in (tmp_path / "labels.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in rows] == [e.id for e in read_dataset(synthetic_dataset).all_episodes()]
    assert set(rows[0]) >= {"episode", "split", "instruction", "p_success", "decision", "operating_point", "label"}
    for split in ("train", "valid", "test"):
        code, _, err = run(capsys, "eval", "--checkpoint", trained_run, "--data", synthetic_dataset, "--cache", cache,
                           "--split", split, "--no-labels", "--operating-point", "accuracy", "--device", device,
                           "--report", tmp_path / f"{split}.json")
        assert code == 0, err
        want = json.loads((tmp_path / f"{split}.json").read_text())["predictions"]
        got = [r for r in rows if r["split"] == split]
        assert [r["episode"] for r in got] == [p["episode"] for p in want]
        assert max(abs(r["p_success"] - p["p_success"]) for r, p in zip(got, want)) < 1e-6
        assert [(r["decision"], r["label"], r["operating_point"]) for r in got] == \
               [(p["decision"], p["label"], "accuracy") for p in want]

    code, _, err = run(capsys, "label", "--checkpoint", trained_run, "--data", synthetic_dataset, "--cache", cache,
                       "--out", tmp_path / "labels.parquet", "--operating-point", "accuracy", "--device", device)
    assert code == 0, err
    import pyarrow.parquet as pq

    assert pq.read_table(tmp_path / "labels.parquet").to_pylist() == rows


def test_unlabelled_episodes_are_labelled(trained_run, tmp_path, capsys):
    data = write_synthetic(tmp_path / "fleet", counts=(("test", 6),), seed=3)
    info = json.loads((data / "info.json").read_text())
    for entry in info.values():
        entry["succeeded"] = None  # fleet logs: no outcome recorded
    (data / "info.json").write_text(json.dumps(info))
    code, out, err = run(capsys, "label", "--checkpoint", trained_run, "--data", data, "--cache", tmp_path / "c",
                         "--out", tmp_path / "fleet.jsonl", "--device", "cpu")
    assert code == 0, err
    rows = [json.loads(line) for line in (tmp_path / "fleet.jsonl").read_text().splitlines()]
    assert len(rows) == 6 and all(r["label"] is None and 0 <= r["p_success"] <= 1 for r in rows)


def _one_line_error(capsys, *argv) -> str:
    code, out, err = run(capsys, *argv)
    assert code == 2 and err.count("\n") == 1, (code, out, err)
    return err


def test_user_errors_are_one_line_and_write_nothing(trained_run, synthetic_dataset, tmp_path, capsys, monkeypatch):
    base = ["label", "--checkpoint", trained_run, "--data", synthetic_dataset, "--cache", tmp_path / "c"]
    assert "give a .jsonl (JSON lines) or .parquet file" in _one_line_error(capsys, *base, "--out", tmp_path / "x.csv")
    assert "--shard 4/4: need 0 <= I < N" in _one_line_error(capsys, *base, "--out", tmp_path / "x.jsonl",
                                                             "--shard", "4/4")
    assert "--ray-cpus: only with --ray" in _one_line_error(capsys, *base, "--out", tmp_path / "x.jsonl",
                                                            "--ray-cpus", "2")
    assert "would be inside the input folder" in _one_line_error(capsys, *base, "--out",
                                                                 Path(synthetic_dataset) / "x.jsonl")
    assert "no 'nope' split" in _one_line_error(capsys, *base, "--out", tmp_path / "x.jsonl", "--splits", "nope")
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # as if not installed
    assert "Parquet needs pyarrow: pip install 'spom[robot]'" in _one_line_error(
        capsys, *base, "--out", tmp_path / "x.parquet")
    monkeypatch.setitem(sys.modules, "ray", None)
    assert "--ray needs Ray: pip install 'spom[ray]'" in _one_line_error(capsys, *base, "--out",
                                                                         tmp_path / "x.jsonl", "--ray")
    assert "--ray needs Ray" in _one_line_error(capsys, "features", "--data", synthetic_dataset, "--cache",
                                                tmp_path / "c", "--ray")
    assert not list(tmp_path.rglob("x.*"))

    code, _, err = run(capsys, *base, "--out", tmp_path / "y.jsonl", "--splits", "test", "--device", "cpu")
    assert code == 0, err
    before = (tmp_path / "y.jsonl").read_bytes()
    err = _one_line_error(capsys, *base, "--out", tmp_path / "y.jsonl", "--splits", "test",
                          "--operating-point", "recall:0.9", "--device", "cpu")
    assert "job.json: the parts there were written by another label job (differs in: operating_point)" in err
    assert (tmp_path / "y.jsonl").read_bytes() == before


def test_a_narrator_narrates_every_image_ahead_of_train(synthetic_dataset, tmp_path, capsys, monkeypatch):
    """A narrator family registered the way a plugin would (a local HF model takes minutes an
    image at the paper's decoding on this CPU): the pass narrates each distinct image once, the
    NR text backbone embeds the narratives, and train then asks the narrator nothing."""
    from spom.narration import narrator as registry

    monkeypatch.setattr(registry, "_FAMILIES", dict(registry._FAMILIES))
    asked = []

    @registry.register_narrator("shade")
    class Shade(registry.Narrator):  # says how bright the image's top half is
        spec_form = "shade:<word>"

        def __init__(self, word):
            self.id = f"shade:{word}"

        @classmethod
        def from_spec(cls, spec, name, base_url, api_key_env, policy, decoding):
            return cls(name)

        def describe(self, image, prompt):
            from spom.data.images import load_rgb

            asked.append(image)
            top = load_rgb(image)[: load_rgb(image).shape[0] // 2].mean()
            return "in the image, the top is white." if top > 200 else "in the image, the top is dark."

    data = write_synthetic(tmp_path / "data", counts=(("train", 9), ("valid", 3), ("test", 3)))
    narrated = ["--data", data, "--cache", tmp_path / "c", "--set", "representation.narrator=shade:v1",
                "--device", "cpu"]
    code, out, err = run(capsys, "features", *narrated)
    assert code == 0, err
    distinct = len({image_key(p) for e in read_dataset(data).all_episodes() for p in (e.before, e.after)})
    assert counts_line(out, "narrator") == f"narrator: {distinct} computed, 0 already cached"
    assert len(asked) == distinct
    texts = FeatureCache(tmp_path / "c")
    from spom.backbones import create_backbone
    from spom.features.extract import cache_id

    bid = cache_id(create_backbone("minilm-l6"))
    assert texts.get(bid, text_key("in the image, the top is white.")) is not None
    asked.clear()
    code, out, err = run(capsys, "train", *narrated, "--out", tmp_path / "run", "--epochs", "1", *SMALL)
    assert code == 0, err
    assert ", 0 computed" in next(line for line in out.splitlines() if line.startswith("features: ")), out
    assert asked == []


def _spom(*argv) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent.parent / "src"),
                                                        os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen([sys.executable, "-m", "spom.cli", *map(str, argv)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _kill_when(proc: subprocess.Popen, ready, what: str) -> None:
    """SIGKILL proc as soon as ready() holds (polled); fails if proc ended first."""
    deadline = time.monotonic() + 300
    while not ready():
        assert proc.poll() is None, f"the run ended before {what}: {proc.stderr.read().decode()[-2000:]}"
        assert time.monotonic() < deadline, f"no {what} after 300 s"
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def test_label_killed_anywhere_then_rerun_is_the_uninterrupted_file(trained_run, tmp_path, capsys):
    data = write_synthetic(tmp_path / "data", counts=(("test", 90),), seed=5)
    label = ["label", "--checkpoint", trained_run, "--data", data, "--batch", "2", "--device", "cpu"]
    assert run(capsys, *label, "--cache", tmp_path / "ref-cache", "--out", tmp_path / "ref.jsonl")[0] == 0
    want = (tmp_path / "ref.jsonl").read_bytes()
    cache, out = tmp_path / "cache", tmp_path / "labels.jsonl"
    parts = tmp_path / "labels.jsonl.parts"

    # killed in the features stage: some entries written, no part yet
    _kill_when(_spom(*label, "--cache", cache, "--out", out), lambda: n_entries(cache) >= 40, "40 cache entries")
    kept = {p: p.stat().st_mtime_ns for p in Path(cache).rglob("*.npz")}
    assert not list(parts.glob("part-*")) and not out.exists()

    # killed again while labelling: the features from before are not recomputed
    _kill_when(_spom(*label, "--cache", cache, "--out", out), lambda: len(list(parts.glob("part-*"))) >= 3, "3 parts")
    assert all(p.stat().st_mtime_ns == t for p, t in kept.items())
    done = {p: p.stat().st_mtime_ns for p in parts.glob("part-*.jsonl")}
    assert 3 <= len(done) < 45 and not out.exists()

    code, text, err = run(capsys, *label, "--cache", cache, "--out", out)
    assert code == 0, err
    assert out.read_bytes() == want  # complete, and the bytes of the run never interrupted
    assert f"({45 - len(done)} chunks computed, {len(done)} kept from an earlier run)" in text
    assert all(p.stat().st_mtime_ns == t for p, t in done.items())  # kept parts not rewritten
    assert "corrupt" not in text and entries(cache) == entries(tmp_path / "ref-cache")


@pytest.mark.parametrize("command", ["features", "label"])
def test_every_option_has_help_and_shows_its_default(command):
    from test_faults_data import test_every_option_has_help_and_shows_its_default as check

    check((command,))
