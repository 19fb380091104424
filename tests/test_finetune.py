"""Unfrozen backbones: `spom train --unfreeze` fine-tunes EfficientNet-Lite0 with the decoder, the
checkpoint holds the fine-tuned weights, and spom.load predicts with them.

EfficientNet-Lite0 runs at 64×64 here (its real weights and code, registered under a test name)
so that fine-tuning on the CPU takes seconds.
"""

import contextlib
import dataclasses
import io
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import spom
from conftest import preset_file, tiny_preset, write_synthetic
from spom.cli import main
from spom.data.layout import read_dataset
from spom.backbones.efficientnet import EfficientNetLite
from spom.backbones.registry import Backbone, create_backbone, register
from spom.representation import RepresentationConfig
from spom.errors import SpomError
from spom.experiment import train_run
from spom.metrics import classification_report

SMALL = "efficientnet-lite0-64px"
register(SMALL)(lambda: EfficientNetLite("efficientnet-lite0", size=64))


class MeanColour(Backbone):
    """An image backbone with frozen features only (no preprocess / forward_batch)."""

    kind, id, outputs = "image", "mean-colour/v1", {"pooled": (1, 3)}

    @torch.no_grad()
    def encode(self, batch):
        return {"pooled": torch.tensor(np.stack([im.reshape(-1, 3).mean(0) / 255 for im in batch]),
                                       dtype=torch.float32)[:, None]}


register("mean-colour")(MeanColour)


def small_preset(sr=(f"{SMALL}:pooled", f"{SMALL}:grid")):
    p = tiny_preset(epochs=2)
    rep = RepresentationConfig(sr=list(sr), nr=[], grid_pool=2)
    return dataclasses.replace(p, name="small", representation=rep,
                               train=dataclasses.replace(p.train, backbone_lr=1e-3))


@pytest.fixture(scope="module")
def finetuned(tmp_path_factory):
    """`spom train --unfreeze` (all image backbones) on a small synthetic dataset."""
    tmp = tmp_path_factory.mktemp("finetune")
    data = write_synthetic(tmp / "data", counts=(("train", 12), ("valid", 4), ("test", 6)))
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["train", "--data", str(data), "--out", str(tmp / "run"), "--preset", preset_file(tmp, small_preset()),
                     "--unfreeze", "--backbone-lr", "1e-3", "--cache", str(tmp / "cache")])
    assert code == 0
    return {"data": data, "run": tmp / "run", "cache": tmp / "cache", "stdout": out.getvalue()}


def test_cost_warning_is_printed_before_training(finetuned):
    lines = finetuned["stdout"].splitlines()
    warning = [ln for ln in lines if ln.startswith("warning:")]
    assert len(warning) == 1 and lines.index(warning[0]) == 0
    assert f"fine-tuning {SMALL} end to end" in warning[0] and "~32 images an epoch" in warning[0]
    assert "no feature cache" in warning[0]


def test_checkpoint_holds_changed_backbone_weights_and_says_fine_tuned(finetuned):
    ck = finetuned["run"] / "checkpoint"
    cfg = json.loads((ck / "config.json").read_text())
    assert cfg["preset"]["train"]["unfreeze"] == [SMALL] and cfg["preset"]["train"]["backbone_lr"] == 1e-3
    assert cfg["representations"]["fine_tuned"] == [SMALL]
    layout = cfg["layout"]  # the fine-tuned backbone's slots, as its pooled outputs will be
    assert layout["fine_tuned"] == [SMALL]
    assert [(s["source"], s["tokens"], s["dim"]) for s in layout["image"]] == [(f"{SMALL}:pooled", 1, 1280),
                                                                             (f"{SMALL}:grid", 4, 112)]
    state = load_file(str(ck / "model.safetensors"))
    net = create_backbone(SMALL).net
    pretrained = net.state_dict()
    tuned = {k.split(".", 2)[2]: v for k, v in state.items() if k.startswith(f"nets.{SMALL}.")}
    assert set(tuned) == set(pretrained)
    changed = {k for k, v in pretrained.items() if not torch.equal(v, tuned[k])}
    # every weight on the way to the features moved (the classifier _fc is not used); the
    # BatchNorm statistics stayed (the backbone runs in eval mode)
    assert changed == {k for k, _ in net.named_parameters() if not k.startswith("_fc.")}
    assert any(k.startswith("head.") for k in state)  # the decoder beside the backbone, one model
    # the feature cache holds no features of the fine-tuned backbone, only the language ones
    assert len([p for p in finetuned["cache"].iterdir() if p.is_dir()]) == 1


def test_loaded_model_reproduces_training_predictions_and_differs_from_frozen(finetuned, capsys):
    pred = spom.load(finetuned["run"])
    assert pred.representations["fine_tuned"] == [SMALL]
    eps = read_dataset(finetuned["data"]).split("test")
    probs = pred.predict_episodes(eps, progress=False)
    metrics = json.loads((finetuned["run"] / "checkpoint/config.json").read_text())["metrics"]["test"]
    again = classification_report([e.label for e in eps], probs, pred.threshold)
    assert again["brier"] == pytest.approx(metrics["brier"], abs=1e-9)  # the same probabilities as in training
    one = pred.predict(eps[0].instruction, eps[0].before, eps[0].after)
    assert one == pytest.approx(probs[0], abs=1e-6)

    frozen = spom.load(finetuned["run"])  # the same decoder on the pretrained backbone
    frozen.model.nets[SMALL].load_state_dict(create_backbone(SMALL).net.state_dict())
    assert np.abs(frozen.predict_episodes(eps, progress=False) - probs).max() > 1e-4

    code = main(["predict", "--checkpoint", str(finetuned["run"]), "--instruction", eps[0].instruction,
                 "--before", str(eps[0].before), "--after", str(eps[0].after), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["p_success"] == pytest.approx(one, abs=1e-6)
    assert out["representations"]["fine_tuned"] == [SMALL]


def test_backbones_that_cannot_be_unfrozen_give_one_line_errors(tmp_path, capsys):
    data = write_synthetic(tmp_path / "data", counts=(("train", 4), ("valid", 2)))
    p = small_preset(sr=["mean-colour:pooled"])
    p = dataclasses.replace(p, train=dataclasses.replace(p.train, unfreeze=["mean-colour"]))
    with pytest.raises(SpomError, match="backbone 'mean-colour' cannot be unfrozen") as e:
        train_run(read_dataset(data), tmp_path / "run", p, cache_dir=tmp_path / "c")
    assert "\n" not in str(e.value) and not (tmp_path / "run").exists()
    code = main(["train", "--data", str(data), "--out", str(tmp_path / "r2"), "--unfreeze", "minilm-l6"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0].startswith("spom: error: --unfreeze minilm-l6: not an image backbone") and "efficientnet-lite0" in err[0]
    code = main(["train", "--data", str(data), "--out", str(tmp_path / "r3"), "--backbone-lr", "1e-4"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == ["spom: error: --backbone-lr: only with --unfreeze (frozen backbones are not trained)"]
    assert not (tmp_path / "r2").exists() and not (tmp_path / "r3").exists()


@pytest.mark.parametrize("family", ["hf-vit", "hf-dinov2", "clip-rn"])
def test_paper_image_families_can_be_unfrozen(tmp_path, family):
    """The paper's unfrozen table fine-tunes ViT, DINOv2 and CLIP: their backbones give the frozen
    features through the same differentiable path, and gradients reach their weights."""
    from tiny_models import make_dinov2, make_vit, sample_images, save_clip_resnet

    made = {"hf-vit": make_vit, "hf-dinov2": make_dinov2,
            "clip-rn": lambda f: save_clip_resnet(f)}[family](tmp_path / family)
    bb = create_backbone(f"{family}:{made}")
    assert bb.trainable
    images = sample_images()
    pixels = bb.preprocess(images)
    frozen = bb.encode(images)
    out = bb.forward_batch(pixels)
    for name, t in frozen.items():
        assert torch.allclose(out[name], t, atol=1e-5) and out[name].requires_grad
    sum(t.sum() for t in out.values()).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in bb.net.parameters())


def test_hf_vit_fine_tunes_through_spom_train(tmp_path):
    from tiny_models import make_vit

    vit = f"hf-vit:{make_vit(tmp_path / 'vit')}"
    data = write_synthetic(tmp_path / "data", counts=(("train", 8), ("valid", 4)))
    p = small_preset(sr=[f"{vit}:cls", f"{vit}:grid"])
    p = dataclasses.replace(p, train=dataclasses.replace(p.train, unfreeze=[vit]))
    train_run(read_dataset(data), tmp_path / "run", p, cache_dir=tmp_path / "c", progress=False)
    state = load_file(str(tmp_path / "run/checkpoint/model.safetensors"))
    tuned = {k: v for k, v in state.items() if k.startswith("nets.")}
    pretrained = create_backbone(vit).net.state_dict()
    assert len(tuned) == len(pretrained)
    assert any(not torch.equal(v, pretrained[k.split(".", 2)[2]]) for k, v in tuned.items())
    assert spom.load(tmp_path / "run").representations["fine_tuned"] == [vit]
