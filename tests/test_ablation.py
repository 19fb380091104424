"""The paper's attention ablation: self-attention over [src; tgt] instead of cross-attention."""

import dataclasses
import json

import pytest
import torch

import spom
from spom.checkpoint import load_checkpoint, save_checkpoint
from spom.cli import main
from spom.data.layout import read_dataset
from spom.errors import SpomError
from spom.model.config import offline_preset, paper_preset
from spom.model.repformer import LambdaRepformer, SelfAttentionStage, self_attention_layers

IMAGE = {"e:pooled": (1, 1280), "e:grid": (49, 112)}
TEXT = {"t:tokens": (16, 384), "t:pooled": (1, 384)}


def _inputs(b=3):
    g = torch.Generator().manual_seed(1)
    before = {s: torch.randn(b, *shape, generator=g) for s, shape in IMAGE.items()}
    after = {s: torch.randn(b, *shape, generator=g) for s, shape in IMAGE.items()}
    texts = {s: torch.randn(b, *shape, generator=g) for s, shape in TEXT.items()}
    mask = torch.ones(b, 17, dtype=torch.bool)
    mask[:, 5:16] = False  # padding of a 5-token instruction
    return before, after, texts, mask


def _self(cfg):
    return dataclasses.replace(cfg, attention="self")


@pytest.mark.parametrize("variant", ["contrastive", "after_only", "instruction_only"])
@pytest.mark.parametrize("explicit_difference", [False, True])
def test_self_attention_shapes_and_padding_invariance(variant, explicit_difference):
    cfg = dataclasses.replace(_self(offline_preset().decoder), variant=variant,
                              explicit_difference=explicit_difference)
    torch.manual_seed(0)
    m = LambdaRepformer(cfg, IMAGE, TEXT).eval()
    assert isinstance(m.align, SelfAttentionStage)
    before, after, texts, mask = _inputs()
    out = m(before, after, texts, mask)
    assert out.shape == (3, 2) and torch.isfinite(out).all()
    padded = {s: t.clone() for s, t in texts.items()}
    padded["t:tokens"][:, 5:] = 99.0  # what padded positions hold must not matter
    assert torch.allclose(out, m(before, after, padded, mask), atol=1e-5)
    real = {s: t.clone() for s, t in texts.items()}
    real["t:tokens"][:, :5] += 1.0  # the real tokens do
    assert not torch.allclose(out, m(before, after, real, mask), atol=1e-5)
    moved = not torch.allclose(out, m({s: t + 1 for s, t in before.items()}, after, texts, mask), atol=1e-5)
    assert moved == (variant == "contrastive")


def test_stage_output_is_the_tgt_positions_of_one_self_attention_stack():
    cfg = _self(dataclasses.replace(offline_preset().decoder, dropout=0.0))
    stage = SelfAttentionStage(cfg).eval()
    src, tgt = torch.randn(2, 4, cfg.d_model), torch.randn(2, 6, cfg.d_model)
    src_pad = torch.tensor([[False, False, True, True], [False, True, True, True]])
    out = stage(src, tgt, src_pad)
    assert out.shape == tgt.shape
    full = stage.stack(torch.cat([src, tgt], 1), src_key_padding_mask=torch.cat(
        [src_pad, torch.zeros(2, 6, dtype=torch.bool)], 1))
    assert torch.allclose(out, full[:, 4:], atol=1e-6)
    # sample 1 sees only its first src token: the same as giving it that token alone
    assert torch.allclose(out[1], stage(src[1:, :1], tgt[1:])[0], atol=1e-5)


def test_parameter_count_matches_cross_attention_at_paper_shape():
    shrunk = dataclasses.replace(paper_preset().decoder, d_model=64, ff=256)  # 4+4 layers, 8 heads
    for cfg in (shrunk, paper_preset().decoder):
        counts = [sum(p.numel() for p in LambdaRepformer(dataclasses.replace(cfg, attention=a), IMAGE, TEXT)
                      .parameters()) for a in ("cross", "self")]
        assert abs(counts[1] / counts[0] - 1) < 0.05, counts
    assert self_attention_layers(paper_preset().decoder) == 9  # 4 + 4, plus the cross-attention budget
    with pytest.raises(SpomError, match="unknown decoder attention 'both'"):
        LambdaRepformer(dataclasses.replace(shrunk, attention="both"), IMAGE, TEXT)


def test_self_attention_checkpoint_round_trip(tmp_path):
    p = offline_preset()
    p = dataclasses.replace(p, decoder=_self(p.decoder))
    torch.manual_seed(0)
    m = LambdaRepformer(p.decoder, IMAGE, TEXT).eval()
    save_checkpoint(tmp_path / "ck", m, p, {"image_shapes": IMAGE, "text_shapes": TEXT, "backbones": {}})
    assert json.loads((tmp_path / "ck/config.json").read_text())["preset"]["decoder"]["attention"] == "self"
    loaded, preset, _ = load_checkpoint(tmp_path / "ck")
    assert preset.decoder.attention == "self" and isinstance(loaded.contrast, SelfAttentionStage)
    inputs = _inputs()
    assert torch.equal(m(*inputs), loaded(*inputs))


def test_spom_train_attention_self_trains_and_predicts(synthetic_dataset, tmp_path, capsys):
    code = main(["train", "--data", str(synthetic_dataset), "--out", str(tmp_path / "run"), "--epochs", "2",
                 "--attention", "self", "--cache", str(tmp_path / "cache")])
    assert code == 0, capsys.readouterr().err
    pred = spom.load(tmp_path / "run")
    assert pred.preset.decoder.attention == "self" and isinstance(pred.model.align, SelfAttentionStage)
    eps = read_dataset(synthetic_dataset).split("test")
    probs = pred.predict_episodes(eps, progress=False)
    assert probs.shape == (len(eps),) and ((0 <= probs) & (probs <= 1)).all()
    assert len(set(probs.round(6))) > 1  # not one constant answer
    hist = json.loads((tmp_path / "run/checkpoint/config.json").read_text())["history"]
    assert len(hist) == 2 and all(h["loss"] > 0 for h in hist)
