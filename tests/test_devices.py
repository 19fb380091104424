"""Devices and precision: every model-running path on each device this machine has (the CPU
always; CUDA / MPS where present), a missing device as one line, and training one can watch
(metrics.jsonl, the spom logger, TensorBoard)."""

import json
import logging

import numpy as np
import pytest
import torch

import spom
from conftest import tiny_preset, write_synthetic
from spom.cli import main
from spom.data.layout import read_dataset
from spom.device import available_devices, resolve_device
from spom.errors import SpomError
from spom.experiment import train_run

DEVICES = available_devices()


def test_auto_is_the_best_device_present_and_cpu_is_always_there():
    assert DEVICES[0] == "cpu"
    want = "cuda" if torch.cuda.is_available() else ("mps" if "mps" in DEVICES else "cpu")
    assert resolve_device("auto").type == want


def _absent_device() -> str:
    """A CUDA device this machine does not have: `cuda` without a GPU, one past the last with."""
    return f"cuda:{torch.cuda.device_count()}" if torch.cuda.is_available() else "cuda"


def test_a_device_that_is_not_there_is_one_line_exit_2(trained_run, synthetic_dataset, capsys):
    ep = read_dataset(synthetic_dataset).split("test")[0]
    for device, message in ((_absent_device(), "--device cuda"), ("tpu", "expected auto, cpu, cuda, cuda:N or mps")):
        code = main(["predict", "--checkpoint", str(trained_run), "--instruction", ep.instruction,
                     "--before", str(ep.before), "--after", str(ep.after), "--device", device])
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1 and message in err, err
    with pytest.raises(SpomError, match="--device"):
        spom.load(trained_run, device=_absent_device())


@pytest.mark.parametrize("device", DEVICES)
def test_predictions_are_the_same_on_every_device(trained_run, synthetic_dataset, device):
    eps = read_dataset(synthetic_dataset).split("test")
    ref = spom.load(trained_run, device="cpu").predict_episodes(eps, progress=False)
    pred = spom.load(trained_run, device=device)
    assert pred.model.device.type == torch.device(device).type and pred.device.startswith(device.split(":")[0])
    assert np.abs(pred.predict_episodes(eps, progress=False) - ref).max() < 1e-4
    half = spom.load(trained_run, device=device, precision="bf16")
    assert half.device.endswith("bf16)")
    # bf16 keeps ~3 digits, in the backbones too: the offline stage 1 reads the before/after
    # feature difference alone (difference_only), so a logit moves by up to ~1, P by up to ~0.2
    # (0.18 on these episodes; 0.07 when stage 1 also saw λ(after)); the answers stay the same
    p = half.predict_episodes(eps, progress=False)
    assert np.abs(p - ref).max() < 0.25 and ((p >= 0.5) == (ref >= 0.5)).all()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp16"])
def test_training_runs_on_every_device_and_the_checkpoint_loads_anywhere(device, precision, tmp_path):
    data = write_synthetic(tmp_path / "data", counts=(("train", 12), ("valid", 4), ("test", 4)))
    summary = train_run(read_dataset(data), tmp_path / "run", tiny_preset(epochs=2), cache_dir=tmp_path / "c",
                        progress=False, device=device, precision=precision)
    assert summary["device"].startswith(device) and summary["device"].endswith(f"{precision})")
    runs = [json.loads(line) for line in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    assert [(r["model"], r["seed"], r["epoch"]) for r in runs] == [("contrastive", 0, 0), ("contrastive", 0, 1)]
    assert all(np.isfinite(r["loss"]) and 0 <= r["valid_accuracy"] <= 1 and r["lr"] > 0 and r["seconds"] >= 0
               for r in runs)
    on_cpu = spom.load(tmp_path / "run", device="cpu")  # weights stored device-independent
    assert on_cpu.model.device.type == "cpu"
    ep = read_dataset(data).split("test")[0]
    assert 0.0 <= on_cpu.predict(ep.instruction, ep.before, ep.after) <= 1.0


def test_messages_go_through_the_spom_logger_and_quiet_silences_them(synthetic_dataset, tmp_path, capsys, caplog):
    with caplog.at_level(logging.INFO, logger="spom"):
        train_run(read_dataset(synthetic_dataset), tmp_path / "lib", tiny_preset(epochs=1), cache_dir=tmp_path / "c",
                  progress=False)
    assert any(r.name == "spom" and r.getMessage().startswith("features: ") for r in caplog.records)
    args = ["train", "--data", str(synthetic_dataset), "--cache", str(tmp_path / "c"), "--epochs", "1",
            "--set", "decoder.d_model=32", "--set", "decoder.n_heads=2", "--device", "cpu"]
    assert main(args + ["--out", str(tmp_path / "loud")]) == 0
    loud = capsys.readouterr().out
    assert "features: " in loud and "device: cpu (fp32)" in loud
    assert main(["--quiet", *args, "--out", str(tmp_path / "quiet")]) == 0
    quiet = capsys.readouterr().out
    assert "features: " not in quiet and "valid accuracy" in quiet  # the result is still printed


def test_log_to_tensorboard_writes_event_files(synthetic_dataset, tmp_path, capsys):
    pytest.importorskip("tensorboard")
    code = main(["train", "--data", str(synthetic_dataset), "--out", str(tmp_path / "run"), "--cache",
                 str(tmp_path / "c"), "--epochs", "2", "--log-to", "tensorboard"])
    assert code == 0, capsys.readouterr().err
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "run/tensorboard"))
    events.Reload()
    loss = events.Scalars("contrastive/seed0/loss")
    assert [e.step for e in loss] == [0, 1]
    lines = [json.loads(x) for x in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    assert [e.value for e in loss] == pytest.approx([r["loss"] for r in lines])
