"""The paper's attention ablation: self-attention over [src; tgt] instead of cross-attention."""

import dataclasses
import json

import pytest
import torch

import spom
from conftest import preset_file, write_synthetic
from spom.cli import main
from spom.data.layout import read_dataset
from spom.representation import RepresentationConfig
from spom.errors import SpomError
from spom.presets import get_preset
from spom.representation import TokenLayout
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
    cfg = dataclasses.replace(_self(get_preset("offline").decoder), variant=variant,
                              explicit_difference=explicit_difference)
    torch.manual_seed(0)
    m = LambdaRepformer(cfg, TokenLayout.from_shapes(IMAGE, TEXT)).eval()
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
    cfg = _self(dataclasses.replace(get_preset("offline").decoder, dropout=0.0))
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
    shrunk = dataclasses.replace(get_preset("paper").decoder, d_model=64, ff=256)  # 4+4 layers, 8 heads
    for cfg in (shrunk, get_preset("paper").decoder):
        counts = [sum(p.numel() for p in LambdaRepformer(dataclasses.replace(cfg, attention=a), TokenLayout.from_shapes(IMAGE, TEXT))
                      .parameters()) for a in ("cross", "self")]
        assert abs(counts[1] / counts[0] - 1) < 0.05, counts
    assert self_attention_layers(get_preset("paper").decoder) == 9  # 4 + 4, plus the cross-attention budget
    with pytest.raises(SpomError, match="field 'decoder.attention' must be one of cross, self"):
        dataclasses.replace(shrunk, attention="both")


def test_self_attention_checkpoint_round_trip(tmp_path):
    p = get_preset("offline")
    p = dataclasses.replace(p, decoder=_self(p.decoder))
    torch.manual_seed(0)
    m = LambdaRepformer(p.decoder, TokenLayout.from_shapes(IMAGE, TEXT)).eval()
    m.save_pretrained(tmp_path / "ck", p.to_dict(), {"backbones": {}})
    assert json.loads((tmp_path / "ck/config.json").read_text())["preset"]["decoder"]["attention"] == "self"
    loaded = LambdaRepformer.from_pretrained(tmp_path / "ck")
    assert loaded.cfg.attention == "self" and isinstance(loaded.contrast, SelfAttentionStage)
    inputs = _inputs()
    assert torch.equal(m(*inputs), loaded(*inputs))


@pytest.fixture(scope="module")
def small_data(tmp_path_factory):
    """A small dataset with narratives, and one feature cache for this module's runs."""
    tmp = tmp_path_factory.mktemp("ablation")
    data = write_synthetic(tmp / "data", counts=(("train", 12), ("valid", 4), ("test", 4)), narratives=True)
    return data, tmp / "cache"


def test_spom_train_attention_self_trains_and_predicts(small_data, tmp_path, capsys):
    data, cache = small_data
    code = main(["train", "--data", str(data), "--out", str(tmp_path / "run"), "--epochs", "2",
                 "--attention", "self", "--cache", str(cache)])
    assert code == 0, capsys.readouterr().err
    pred = spom.load(tmp_path / "run")
    assert pred.preset.decoder.attention == "self" and isinstance(pred.model.align, SelfAttentionStage)
    eps = read_dataset(data).split("test")
    probs = pred.predict_episodes(eps, progress=False)
    assert probs.shape == (len(eps),) and ((0 <= probs) & (probs <= 1)).all()
    assert len(set(probs.round(6))) > 1  # not one constant answer
    hist = json.loads((tmp_path / "run/checkpoint/config.json").read_text())["history"]
    assert len(hist) == 2 and all(h["loss"] > 0 for h in hist)


def tiny_paper_preset():
    """The paper preset's decoder shape (4+4 layers, 8 heads, post-LN, dropout 0.4, Adam with
    coupled L2) at d 32 / FF 64, with SR, AR and NR all present on offline backbones (the grid
    pooled to 7×7 so that it runs in seconds)."""
    p = get_preset("paper")
    rep = RepresentationConfig(sr=["efficientnet-lite0:grid"], ar=["efficientnet-lite0:pooled"],  # AR stand-in
                               nr=["minilm-l6:pooled"], language=["minilm-l6:tokens", "minilm-l6:pooled"],
                               grid_pool=2)
    return dataclasses.replace(p, name="paper-tiny", representation=rep,
                               decoder=dataclasses.replace(p.decoder, d_model=32, ff=64),
                               train=dataclasses.replace(p.train, epochs=2, batch_size=4))


def test_paper_shaped_decoder_with_sr_ar_nr_end_to_end(small_data, tmp_path, capsys):
    data, cache = small_data
    code = main(["train", "--data", str(data), "--out", str(tmp_path / "run"),
                 "--preset", preset_file(tmp_path, tiny_paper_preset()), "--cache", str(cache)])
    out, err = capsys.readouterr()
    assert code == 0, err
    want = {"SR": ["efficientnet-lite0:grid"], "AR": ["efficientnet-lite0:pooled"], "NR": ["minilm-l6:pooled"],
            "language": ["minilm-l6:tokens", "minilm-l6:pooled"]}
    assert f"representations used: {json.dumps(want)}" in out
    cfg = json.loads((tmp_path / "run/checkpoint/config.json").read_text())
    d = cfg["preset"]["decoder"]
    assert (d["enc_layers"], d["dec_layers"], d["n_heads"], d["attention"]) == (4, 4, 8, "cross")
    # the token layout, in the documented order [SR, AR, NR]
    assert [(s["slot"], s["source"], s["tokens"], s["dim"]) for s in cfg["layout"]["image"]] == [
        ("sr", "efficientnet-lite0:grid", 49, 112), ("ar", "efficientnet-lite0:pooled", 1, 1280),
        ("nr", "minilm-l6:pooled", 1, 384)]
    assert len(cfg["history"]) == 2
    ep = read_dataset(data).split("test")[1]
    code = main(["predict", "--checkpoint", str(tmp_path / "run"), "--instruction", ep.instruction,
                 "--before", str(ep.before), "--after", str(ep.after), "--json",
                 "--narrative-before", ep.extra["narrative_before"], "--narrative-after", ep.extra["narrative_after"]])
    res = json.loads(capsys.readouterr().out)
    assert code == 0 and 0 <= res["p_success"] <= 1 and res["representations"] == want
    pred = spom.load(tmp_path / "run")
    assert len(pred.model.contrast.encoder.layers) == 4 == len(pred.model.align.decoder.layers)
    assert res["p_success"] == pytest.approx(pred.predict(ep.instruction, ep.before, ep.after,
                                                          ep.extra["narrative_before"], ep.extra["narrative_after"]))
