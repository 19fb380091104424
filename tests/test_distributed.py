"""`torchrun --nproc_per_node 2 spom train` on CPUs (gloo) trains the model one process trains:
the same epoch selected, the same metrics, weights equal to float tolerance, and a checkpoint
that loads in a single process."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import pytest

import spom
from conftest import preset_file, run, tiny_preset


def _preset(folder):
    p = tiny_preset(4)  # no dropout: its masks are drawn per process, everything else is shared
    return preset_file(folder, dataclasses.replace(p, decoder=dataclasses.replace(p.decoder, dropout=0.0)))


@pytest.mark.parametrize("features_in", ["disk"])  # each process reads its slices from the store
def test_two_processes_train_the_model_one_process_trains(synthetic_dataset, tmp_path, capsys, features_in):
    preset = _preset(tmp_path)
    common = ["train", "--data", synthetic_dataset, "--preset", preset, "--seeds", "0", "1",
              "--device", "cpu", "--features-in", features_in]
    code, _, err = run(capsys, *common, "--out", tmp_path / "one", "--cache", tmp_path / "cache1")
    assert code == 0, err
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           "-m", "spom.cli", *map(str, common), "--out", str(tmp_path / "two"),
                           "--cache", str(tmp_path / "cache2")],
                          capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "× 2 processes (torchrun)" in done.stdout
    assert done.stdout.count("valid accuracy") == 1  # process 0 alone reports
    one, two = (json.loads((tmp_path / d / "train_report.json").read_text()) for d in ("one", "two"))
    assert two["processes"] == 2 and one["processes"] == 1
    for a, b in zip(one["models"]["contrastive"]["runs"], two["models"]["contrastive"]["runs"]):
        assert a["best_epoch"] == b["best_epoch"]
        assert a["valid_accuracy"] == b["valid_accuracy"]
        assert a["temperature"] == pytest.approx(b["temperature"], rel=1e-6)
    losses = [[json.loads(line)["loss"] for line in (tmp_path / d / "metrics.jsonl").read_text().splitlines()]
              for d in ("one", "two")]
    assert losses[0] == pytest.approx(losses[1], rel=1e-4)
    # Losses agree to ~1e-5 epoch by epoch (the all-reduce sums in another order; a gradient
    # averaged wrongly moves them by 1e-2); predictions to 5e-3: Adam steps parameters whose
    # gradient is zero in exact arithmetic (the bias before BatchNorm, the attention pool's score
    # bias) by the sign of rounding noise, and in eval mode BatchNorm's running mean lags that drift.
    from spom.data.layout import read_dataset

    test = read_dataset(synthetic_dataset).split("test")
    p1, p2 = (spom.load(tmp_path / d / "checkpoint", device="cpu").predict_episodes(test, progress=False)
              for d in ("one", "two"))  # the checkpoint of two processes is an ordinary one
    assert abs(p1 - p2).max() < 5e-3
    assert one["models"]["contrastive"]["test_accuracy"] == two["models"]["contrastive"]["test_accuracy"]
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == sorted(p.name for p in (tmp_path / "one").iterdir())


def test_parallel_seeds_train_the_models_sequential_training_does(synthetic_dataset, tmp_path, capsys):
    preset = preset_file(tmp_path, tiny_preset(3))
    common = ["train", "--data", synthetic_dataset, "--preset", preset, "--seeds", "0", "1", "--device", "cpu",
              "--cache", tmp_path / "cache"]
    code, _, err = run(capsys, *common, "--out", tmp_path / "one")
    assert code == 0, err
    # two workers of one thread each, as the sequential run's one thread (SPOM_THREADS=1 in tests)
    code, out, err = run(capsys, *common, "--out", tmp_path / "side", "--parallel-seeds", "--threads", "2")
    assert code == 0, err
    for seed in (0, 1):
        a, b = (tmp_path / d / f"seed{seed}/checkpoint/model.safetensors" for d in ("one", "side"))
        assert a.read_bytes() == b.read_bytes()
    logs = [[json.loads(line) for line in (tmp_path / d / "metrics.jsonl").read_text().splitlines()]
            for d in ("one", "side")]
    strip = [[{k: r[k] for k in ("seed", "epoch", "loss", "valid_accuracy")} for r in log] for log in logs]
    assert strip[0] == strip[1] and len(strip[0]) == 6
    code, _, err = run(capsys, *common, "--out", tmp_path / "x", "--parallel-seeds", "--unfreeze")
    assert code == 2 and "--parallel-seeds: not with --unfreeze" in err


def test_parallel_training_queues_every_variants_seeds_and_keeps_their_order(synthetic_dataset, tmp_path):
    """The demo's path: several variants' seeds in one pool of workers (a worker done with one
    variant starts the next), each model as sequential training gives it on one thread."""
    import torch

    from spom.data import read_dataset
    from spom.experiment import train_run

    ds, variants = read_dataset(synthetic_dataset), ("contrastive", "after_only")
    one = train_run(ds, tmp_path / "one", tiny_preset(2), seeds=(0, 1), variants=variants,
                    cache_dir=tmp_path / "cache", progress=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # two workers of one thread each
    try:
        side = train_run(ds, tmp_path / "side", tiny_preset(2), seeds=(0, 1), variants=variants,
                         cache_dir=tmp_path / "cache", progress=False, parallel_seeds=True)
    finally:
        torch.set_num_threads(threads)
    for variant, folder in (("contrastive", ""), ("after_only", "after_only")):
        assert one["models"][variant]["runs"][1]["valid_accuracy"] == side["models"][variant]["runs"][1]["valid_accuracy"]
        for seed in (0, 1):
            a, b = (tmp_path / d / folder / f"seed{seed}/checkpoint/model.safetensors" for d in ("one", "side"))
            assert a.read_bytes() == b.read_bytes()
    logs = [[json.loads(line) for line in (tmp_path / d / "metrics.jsonl").read_text().splitlines()]
            for d in ("one", "side")]
    assert [(r["model"], r["seed"], r["epoch"]) for r in logs[1]] == [(r["model"], r["seed"], r["epoch"]) for r in logs[0]]
    assert [r["model"] for r in logs[1]][::2] == ["contrastive"] * 2 + ["after_only"] * 2
