"""The Ray passes on a local cluster (`ray.init(num_cpus=2)`, one for the module): the same cache
entries and the same label bytes as the single-process pass, and a driver killed mid-pass, then
a rerun: complete, no corrupt entry, nothing recomputed that was already written."""

import time
from pathlib import Path

import pytest

from conftest import run, write_synthetic
from spom.device import available_devices
from test_passes import _kill_when, _spom, counts_line, entries, n_entries

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'spom[ray]')")

DEVICES = [d for d in available_devices() if d != "mps"]  # Ray actors hold CUDA GPUs or CPUs


@pytest.fixture(scope="module")
def cluster():
    """A local Ray of 2 CPUs (its workers inherit this process's environment: spom importable,
    SPOM_THREADS); the CLI in this process uses it, a subprocess joins it by address."""
    ray.init(num_cpus=2, include_dashboard=False)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.mark.parametrize("device", DEVICES)
def test_ray_label_writes_the_single_pass_bytes(cluster, trained_run, synthetic_dataset, tmp_path, capsys, device):
    common = ["label", "--checkpoint", trained_run, "--data", synthetic_dataset, "--batch", "8"]
    code, single, err = run(capsys, *common, "--cache", tmp_path / "single", "--out", tmp_path / "single.jsonl",
                            "--device", device)
    assert code == 0, err
    # on Ray the actors pick their device: `cuda` is the GPU Ray gives each one
    code, on_ray, err = run(capsys, *common, "--cache", tmp_path / "ray", "--out", tmp_path / "ray.jsonl",
                            "--ray", "--device", device.split(":")[0])
    assert code == 0, err
    assert (tmp_path / "ray.jsonl").read_bytes() == (tmp_path / "single.jsonl").read_bytes()
    assert entries(tmp_path / "ray") == entries(tmp_path / "single")  # every cache entry, byte for byte
    for name in ("efficientnet-lite0-stage3", "minilm-l6"):
        assert counts_line(on_ray, name) == counts_line(single, name)


def _settled(cache, quiet_s: float = 2.0, limit_s: float = 60.0) -> int:
    """The entry count once no actor of a killed driver writes any more."""
    seen, since, start = n_entries(cache), time.monotonic(), time.monotonic()
    while time.monotonic() - since < quiet_s and time.monotonic() - start < limit_s:
        time.sleep(0.2)
        now = n_entries(cache)
        if now != seen:
            seen, since = now, time.monotonic()
    return seen


def test_ray_features_driver_killed_then_rerun(cluster, tmp_path, capsys):
    data = write_synthetic(tmp_path / "data", counts=(("test", 60),), seed=7)
    features = ["features", "--data", data, "--batch", "2", "--device", "cpu"]
    code, out, err = run(capsys, *features, "--cache", tmp_path / "ref")
    assert code == 0, err
    total = int(counts_line(out, "efficientnet-lite0-stage3").split(": ")[1].split()[0]) + 4  # + the 4 instructions

    cache = tmp_path / "cache"
    _kill_when(_spom(*features, "--cache", cache, "--ray", cluster), lambda: n_entries(cache) >= 16,
               "16 cache entries")
    written = _settled(cache)
    assert 16 <= written < total
    kept = {p: p.stat().st_mtime_ns for p in Path(cache).rglob("*.npz")}

    code, out, err = run(capsys, *features, "--cache", cache, "--ray")
    assert code == 0, err
    got = {name: counts_line(out, name).split(": ")[1] for name in ("efficientnet-lite0-stage3", "minilm-l6")}
    computed = sum(int(line.split()[0]) for line in got.values())
    cached = sum(int(line.split(", ")[1].split()[0]) for line in got.values())
    assert (computed, cached) == (total - written, written), out  # nothing written is computed again
    assert "corrupt" not in out
    assert all(p.stat().st_mtime_ns == t for p, t in kept.items())
    assert entries(cache) == entries(tmp_path / "ref")  # complete, the single pass's bytes


def test_an_image_gone_mid_pass_is_one_line(cluster, synthetic_dataset, tmp_path):
    """A user error inside a Ray task (the file vanished after the dataset was read) is the one
    SpomError line it is in one process, not Ray's traceback."""
    import dataclasses

    from spom.data.layout import read_dataset
    from spom.errors import SpomError
    from spom.passes.ray_pipeline import RayOptions, features_pass_ray
    from spom.passes.shard import chunked
    from spom.presets import get_preset

    episodes = read_dataset(synthetic_dataset).split("test")
    episodes[0] = dataclasses.replace(episodes[0], after=tmp_path / "gone.jpg")
    with pytest.raises(SpomError, match=r"^\S*gone\.jpg: image file not found$"):
        features_pass_ray(get_preset("offline").representation, [], chunked(episodes, 4), episodes, tmp_path / "c",
                          False, "cpu", "fp32", RayOptions(address=""))
