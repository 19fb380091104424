"""The feature store: tables on disk give the model the same inputs as tables in memory, are found
again when nothing changed, rebuilt when something did, and survive interrupted or torn builds."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from PIL import Image

from conftest import run, tiny_preset, write_synthetic
from spom.data.layout import read_dataset
from spom.device import available_devices
from spom.errors import SpomError
from spom.experiment import load_tables, resolve_representation, train_run
from spom.features.store import FeatureStore, StoredArray
from spom.representation import assemble
from spom.representation.assemble import STORE_CHUNK


def _tables(ds, cache, features_in):
    preset = resolve_representation(tiny_preset(), ds)  # no narratives: SR and AR
    tables, _, _ = load_tables(ds, preset, cache, progress=False, features_in=features_in)
    return tables


def test_stored_table_gives_the_model_the_same_inputs(synthetic_dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(assemble, "STORE_CHUNK", 5)  # several chunks, the last one short
    ds = read_dataset(synthetic_dataset)
    memory, disk = _tables(ds, tmp_path, "memory"), _tables(ds, tmp_path, "disk")
    train_m, train_d = memory["train"], disk["train"]
    assert all(isinstance(t, StoredArray) for t in train_d.before.values())
    assert all(isinstance(t, torch.Tensor) for t in train_m.before.values())
    assert train_d.layout == train_m.layout
    idx = torch.tensor([7, 3, 3, 0, 23, 1, 2])  # any order, repeats, consecutive runs
    for got, want in zip(train_d.batch(idx), train_m.batch(idx)):
        if isinstance(got, dict):
            assert got.keys() == want.keys()
            for k in got:
                assert got[k].dtype == want[k].dtype and torch.equal(got[k], want[k]), k
        else:
            assert torch.equal(got, want)
    # pooled grids (offline preset: 2×2) are not float16 values: stored as float32, exactly
    dtypes = {k: a._np.name for k, a in train_d.before.items()}
    assert dtypes == {"efficientnet-lite0-stage3:pooled": "float16", "efficientnet-lite0-stage3:grid": "float32"}


@pytest.mark.parametrize("device", available_devices())
def test_training_from_the_store_equals_training_in_memory(synthetic_dataset, tmp_path, device):
    ds = read_dataset(synthetic_dataset)
    reports = {}
    for where in ("memory", "disk"):
        s = train_run(ds, tmp_path / where, tiny_preset(2), cache_dir=tmp_path / "cache", progress=False,
                      device=device, features_in=where)
        reports[where] = s["models"]["contrastive"]["runs"][0]
    assert reports["disk"]["valid_accuracy"] == reports["memory"]["valid_accuracy"]
    assert reports["disk"]["temperature"] == reports["memory"]["temperature"]
    if device == "cpu":  # the same inputs in the same order: the same weights, bit for bit
        a = (tmp_path / "memory/checkpoint/model.safetensors").read_bytes()
        assert a == (tmp_path / "disk/checkpoint/model.safetensors").read_bytes()


def test_table_found_again_unless_an_image_changed(tmp_path):
    data = write_synthetic(tmp_path / "data")
    ds = read_dataset(data)
    _tables(ds, tmp_path / "cache", "disk")
    store = tmp_path / "cache" / "tables"
    first = {p.name: p.stat().st_mtime_ns for p in store.iterdir()}
    assert len(first) == 6  # three splits × before / after
    _tables(read_dataset(data), tmp_path / "cache", "disk")
    assert {p.name: p.stat().st_mtime_ns for p in store.iterdir()} == first  # reused, not rewritten
    ep = ds.split("test")[0]
    arr = np.asarray(Image.open(ep.after).convert("RGB")).copy()
    arr[0, 0] = 255 - arr[0, 0]
    Image.fromarray(arr).save(ep.after)
    again = _tables(read_dataset(data), tmp_path / "cache", "disk")
    names = {p.name for p in store.iterdir()}
    assert len(names - set(first)) == 1  # the test split's "after" table, rebuilt
    fresh = _tables(read_dataset(data), tmp_path / "cache", "memory")["test"]
    for k, t in again["test"].after.items():
        assert torch.equal(t[torch.arange(len(t))], fresh.after[k])


def test_interrupted_build_leaves_no_table_and_the_next_build_cleans_up(tmp_path):
    store = FeatureStore(tmp_path)

    def chunks():
        yield {"x": torch.ones(3, 2)}
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        store.write("k", 6, chunks())
    assert list(tmp_path.iterdir()) == [] and store.open("k") is None
    # a build killed outright (SIGKILL) leaves its temp folder; a later build of that key removes it
    (tmp_path / ".k.999999999.tmp").mkdir()
    table = store.write("k", 4, iter([{"x": torch.arange(8.0).reshape(4, 2)}]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k"]
    assert torch.equal(table["x"][torch.tensor([3, 0])], torch.tensor([[6.0, 7.0], [0.0, 1.0]]))


def test_torn_table_is_rebuilt_not_misread(tmp_path, caplog):
    store = FeatureStore(tmp_path)
    store.write("k", 4, iter([{"x": torch.zeros(4, 3)}]))
    npy = tmp_path / "k" / "0.npy"
    with open(npy, "r+b") as f:
        f.truncate(npy.stat().st_size - 2)
    assert store.open("k") is None and not (tmp_path / "k").exists()
    (tmp_path / "j").mkdir()
    (tmp_path / "j" / "table.json").write_text("{not json")
    assert store.open("j") is None and not (tmp_path / "j").exists()
    assert "unreadable" in caplog.text


def test_rows_written_in_a_different_shape_are_refused(tmp_path):
    with pytest.raises(RuntimeError, match="shape"):
        FeatureStore(tmp_path).write("k", 4, iter([{"x": torch.zeros(2, 3)}, {"x": torch.zeros(2, 4)}]))
    assert list(tmp_path.iterdir()) == []


def test_full_disk_while_building_is_one_line(tmp_path, monkeypatch):
    import errno

    from spom.features import store as store_mod

    class FullDisk:  # an array file that fills the disk at its first row
        def __init__(self, path, mode):
            self.real = open(path, mode)

        def write(self, data):
            if len(data) > 200:  # past the .npy header
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.real.write(data)

        def __getattr__(self, name):
            return getattr(self.real, name)

    monkeypatch.setattr(store_mod, "open", FullDisk, raising=False)
    with pytest.raises(SpomError, match=r"^no space left on device writing .*k$"):
        FeatureStore(tmp_path).write("k", 2, iter([{"x": torch.zeros(2, 300)}]))
    assert list(tmp_path.iterdir()) == []


def test_cli_train_and_eval_from_the_store(synthetic_dataset, tmp_path, capsys):
    from conftest import preset_file

    preset = preset_file(tmp_path, tiny_preset(2))
    code, out, err = run(capsys, "train", "--data", synthetic_dataset, "--out", tmp_path / "run", "--preset", preset,
                         "--cache", tmp_path / "cache", "--features-in", "disk")
    assert code == 0, err
    code, out, err = run(capsys, "eval", "--checkpoint", tmp_path / "run", "--data", synthetic_dataset,
                         "--cache", tmp_path / "cache", "--report", tmp_path / "disk.json", "--features-in", "disk")
    assert code == 0, err
    code, out, err = run(capsys, "eval", "--checkpoint", tmp_path / "run", "--data", synthetic_dataset,
                         "--cache", tmp_path / "cache", "--report", tmp_path / "mem.json", "--features-in", "memory")
    assert code == 0, err
    disk, mem = (json.loads((tmp_path / f).read_text()) for f in ("disk.json", "mem.json"))
    assert disk["accuracy"] == mem["accuracy"] and disk["auroc"] == mem["auroc"]


def test_auto_keeps_small_tables_in_memory_and_large_ones_on_disk(tmp_path, monkeypatch):
    from spom.features import store as store_mod

    assert store_mod.choose_store("auto", 10**6, tmp_path) is None
    monkeypatch.setattr(store_mod, "available_memory", lambda: 4 * 10**9)
    assert store_mod.choose_store("auto", 10**9, tmp_path) is None
    assert isinstance(store_mod.choose_store("auto", 10**9 + 1, tmp_path), FeatureStore)
    with pytest.raises(SpomError, match="--features-in 'ssd'"):
        store_mod.choose_store("ssd", 1, tmp_path)
    assert STORE_CHUNK >= 32
