"""A run of several seeds also writes their seed ensemble (RUN/ensemble): one checkpoint whose
P(success) is the seeds' mean calibrated P(success), recalibrated on validation, that loads,
predicts and streams like a single model."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

import spom
from conftest import run
from spom.data.layout import read_dataset
from spom.device import available_devices
from spom.errors import SpomError
from spom.model import LambdaRepformer, SeedEnsemble


@pytest.mark.parametrize("device", available_devices())
def test_the_ensemble_is_the_seeds_mean_probability(trained_run, synthetic_dataset, device):
    ens = spom.load(trained_run / "ensemble", device=device)
    seeds = [spom.load(trained_run / f"seed{s}" / "checkpoint", device=device) for s in (0, 1)]
    assert isinstance(ens.model, SeedEnsemble) and ens.config["ensemble"] == {"members": 2, "seeds": [0, 1]}
    assert ens.config["format_version"] == 3 and "an ensemble of 2 seeds" in ens.config["model"]
    card = (trained_run / "ensemble" / "README.md").read_text()
    assert "an ensemble of 2 seeds" in card and "seeds [0, 1], validation accuracy" in card
    test = read_dataset(synthetic_dataset).split("test")
    table = ens.episode_table(test, progress=False)
    mean = np.mean([s.probs(table) for s in seeds], axis=0)
    t = ens.temperature  # fitted on validation over the mean probabilities: p^(1/t), renormalised
    want = mean ** (1 / t) / (mean ** (1 / t) + (1 - mean) ** (1 / t))
    got = ens.probs(table)
    assert got == pytest.approx(want, abs=1e-5)
    assert not np.allclose(got, seeds[0].probs(table), atol=1e-3)  # not one seed under another name
    # one episode, and the same episode's after image pushed to a stream (context computed once)
    e = test[1]
    p = ens.predict(e.instruction, e.before, e.after)
    assert p == pytest.approx(float(got[1]), abs=1e-5)
    stream = ens.stream(e.instruction, e.before)
    assert stream.push(e.after) == pytest.approx(p, abs=1e-5)


def test_the_run_reports_the_ensemble_it_saved(trained_run):
    report = json.loads((trained_run / "train_report.json").read_text())
    entry = report["models"]["contrastive"]["ensemble"]
    assert entry["seeds"] == [0, 1] and entry["checkpoint"] == str(trained_run / "ensemble")
    config = json.loads((trained_run / "ensemble" / "config.json").read_text())
    v = config["validation"]  # its decisions (operating points) are chosen on its own validation scores
    assert entry["valid_accuracy"] == pytest.approx(np.mean((np.array(v["p_success"]) >= 0.5) == np.array(v["label"])))
    assert entry["test_accuracy"] == config["metrics"]["test"]["accuracy"]
    assert set(config["operating_points"]) >= {"default", "accuracy"}


@pytest.mark.parametrize("seeds", [["0"], ["0", "1"]])
def test_spom_train_says_where_the_ensemble_is_and_one_seed_makes_none(synthetic_dataset, tmp_path, capsys, seeds):
    code, out, err = run(capsys, "train", "--data", synthetic_dataset, "--out", tmp_path / "r",
                         "--cache", tmp_path / "c", "--epochs", 1, "--seeds", *seeds)
    assert code == 0, err
    made = len(seeds) > 1
    assert (tmp_path / "r" / "ensemble").is_dir() == made
    assert (f"ensemble: {tmp_path / 'r' / 'ensemble'} (seeds [0, 1]), validation accuracy " in out) == made


def _tampered(trained_run, tmp_path, change) -> str:
    folder = tmp_path / "ensemble"
    shutil.copytree(trained_run / "ensemble", folder)
    config = json.loads((folder / "config.json").read_text())
    change(config)
    (folder / "config.json").write_text(json.dumps(config))
    return str(folder)


@pytest.mark.parametrize("change, message", [
    (lambda c: c["ensemble"].update(members=10 ** 6), "field 'ensemble.members' must be an integer from 2 to 64"),
    (lambda c: c["ensemble"].update(members=3), "weights do not match the checkpoint config"),
    (lambda c: c.update(format_version=4), "checkpoint format version 4"),
])
def test_a_bad_ensemble_checkpoint_is_one_clear_error(trained_run, test_episode, tmp_path, capsys, change, message):
    folder = _tampered(trained_run, tmp_path, change)
    with pytest.raises(SpomError, match=message):
        spom.load(folder)
    code, _, err = run(capsys, "predict", "--checkpoint", folder, "--instruction", test_episode.instruction,
                       "--before", test_episode.before, "--after", test_episode.after)
    assert code != 0 and len(err.strip().splitlines()) == 1 and folder in err


def test_an_ensemble_is_not_read_as_a_single_model(trained_run):
    with pytest.raises(SpomError, match="holds a seed ensemble: load it with spom.load"):
        LambdaRepformer.from_pretrained(trained_run / "ensemble")


def test_only_models_of_one_recipe_make_an_ensemble(trained_run):
    a, b = (LambdaRepformer.from_pretrained(trained_run / f"seed{s}" / "checkpoint") for s in (0, 1))
    with pytest.raises(SpomError, match="needs at least two models"):
        SeedEnsemble.of([a], [1.0])
    ens = SeedEnsemble.of([a, b], [1.0, 2.0])
    assert torch.equal(ens.temperatures, torch.tensor([1.0, 2.0]))
    b.cfg = dataclasses.replace(b.cfg, dropout=0.0)
    with pytest.raises(SpomError, match="differ in decoder config"):
        SeedEnsemble.of([a, b], [1.0, 1.0])


def test_spom_ensemble_makes_from_seeds_trained_apart_the_model_train_makes(trained_run, synthetic_dataset,
                                                                             tmp_path, capsys):
    seeds = [trained_run / f"seed{s}" / "checkpoint" for s in (0, 1)]
    code, out, err = run(capsys, "ensemble", "--checkpoints", *seeds, "--data", synthetic_dataset,
                         "--cache", tmp_path / "cache", "--out", tmp_path / "ens")
    assert code == 0, err
    assert f"ensemble of 2 (seeds [0, 1]): {tmp_path / 'ens'}, validation accuracy" in out
    made, trained = spom.load(tmp_path / "ens"), spom.load(trained_run / "ensemble")
    assert made.config["ensemble"]["members_from"] == [str(s) for s in seeds]
    assert made.config["ensemble"]["calibrated_on"]["root"] == str(synthetic_dataset)
    assert made.temperature == pytest.approx(trained.temperature)
    assert made.config["operating_points"] == trained.config["operating_points"]
    test = read_dataset(synthetic_dataset).split("test")
    table = made.episode_table(test, progress=False)
    assert made.probs(table) == pytest.approx(trained.probs(table), abs=1e-6)


@pytest.mark.parametrize("which, message", [
    (["seed0"], "--checkpoints: an ensemble needs at least two"),
    (["seed0", "ensemble"], "is a seed ensemble already; give the checkpoints of its seeds"),
])
def test_spom_ensemble_refuses_what_is_no_ensemble_in_one_line(trained_run, synthetic_dataset, tmp_path, capsys,
                                                               which, message):
    checkpoints = [trained_run / w / "checkpoint" if w.startswith("seed") else trained_run / w for w in which]
    code, _, err = run(capsys, "ensemble", "--checkpoints", *checkpoints, "--data", synthetic_dataset,
                       "--cache", tmp_path / "cache", "--out", tmp_path / "ens")
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "ens").exists()
