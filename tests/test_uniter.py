"""The UNITER-style single-stream baseline: one BERT-layout encoder over [CLS; λ(before);
λ(after); instruction]. Its layers load from UNITER / BERT checkpoints exactly (compared with
transformers' own BERT encoder on the same input), it trains, saves, loads and streams like
every other decoder, and a wrong checkpoint is one line naming the file."""

import dataclasses
import json

import pytest
import torch

import spom
from conftest import run, write_synthetic
from spom.data.layout import read_dataset
from spom.device import available_devices
from spom.errors import SpomError
from spom.model.bert_weights import load_encoder
from spom.model.repformer import DecoderConfig, LambdaRepformer, SingleStream
from spom.presets import get_preset
from spom.representation import TokenLayout

IMAGE = {"e:pooled": (1, 24), "e:grid": (9, 16)}
TEXT = {"t:tokens": (6, 20), "t:pooled": (1, 20)}
TINY = dict(variant="single_stream", d_model=32, n_heads=2, enc_layers=2, ff=64, head_hidden=16, dropout=0.0)


def tiny_bert(layers: int = 2, width: int = 32):
    from transformers import BertConfig, BertModel

    torch.manual_seed(3)
    cfg = BertConfig(vocab_size=50, hidden_size=width, num_hidden_layers=layers, num_attention_heads=2,
                     intermediate_size=2 * width, max_position_embeddings=32, hidden_act="gelu",
                     attn_implementation="eager")
    return BertModel(cfg).eval()


def inputs(b=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    before = {s: torch.randn(b, *shape, generator=g) for s, shape in IMAGE.items()}
    after = {s: torch.randn(b, *shape, generator=g) for s, shape in IMAGE.items()}
    texts = {s: torch.randn(b, *shape, generator=g) for s, shape in TEXT.items()}
    mask = torch.ones(b, 7, dtype=torch.bool)
    mask[:, 3:6] = False  # a 3-token instruction, padded
    return before, after, texts, mask


def model(**change):
    torch.manual_seed(0)
    return LambdaRepformer(DecoderConfig(**{**TINY, **change}), TokenLayout.from_shapes(IMAGE, TEXT)).eval()


@pytest.mark.parametrize("device", available_devices())
def test_single_stream_sees_both_images_and_the_real_instruction_tokens(device):
    m = model().to(device)
    assert isinstance(m.single, SingleStream) and m.contrast is None and m.align is None
    before, after, texts, mask = (x.to(device) if torch.is_tensor(x) else {k: v.to(device) for k, v in x.items()}
                                  for x in inputs())
    out = m(before, after, texts, mask)
    assert out.shape == (3, 2) and torch.isfinite(out).all()
    padded = {s: t.clone() for s, t in texts.items()}
    padded["t:tokens"][:, 3:] = 99.0  # what padded positions hold must not matter
    assert torch.allclose(out, m(before, after, padded, mask), atol=1e-5)
    for moved in ({s: t + 1 for s, t in before.items()}, None):
        b, a = (moved, after) if moved is not None else (before, {s: t + 1 for s, t in after.items()})
        assert not torch.allclose(out, m(b, a, texts, mask), atol=1e-4)
    swapped = m(after, before, texts, mask)  # segment embeddings: before and after are not interchangeable
    assert not torch.allclose(out, swapped, atol=1e-4)


def _bert_output(bert, x, mask):
    additive = (~mask)[:, None, None, :].float() * torch.finfo(torch.float32).min  # BERT's: 0 kept, -inf padded
    out = bert.encoder(x, attention_mask=additive)
    return out[0] if isinstance(out, tuple) else out.last_hidden_state


@pytest.mark.parametrize("layout", ["uniter.pt", "bert-folder"])
def test_uniter_and_bert_layers_load_exactly(tmp_path, layout):
    """Our encoder with the checkpoint's layers gives transformers' BERT encoder's output."""
    bert = tiny_bert()
    if layout == "uniter.pt":  # ChenRocks/UNITER's checkpoints: a plain state dict, keys uniter.encoder.layer.N
        path = tmp_path / "uniter-tiny.pt"
        torch.save({f"uniter.{k}": v for k, v in bert.state_dict().items()}, path)
    else:  # a Hugging Face BERT folder (model.safetensors)
        path = tmp_path / "bert"
        bert.save_pretrained(path)
    m = model()
    said = load_encoder(m.single.encoder, str(path))
    assert "2 BERT-layout encoder layers (width 32)" in said and str(path) in said
    x = torch.randn(2, 9, 32)
    mask = torch.ones(2, 9, dtype=torch.bool)
    mask[1, 6:] = False
    ours = m.single.encoder(x, src_key_padding_mask=~mask)
    with torch.no_grad():
        theirs = _bert_output(bert, x, mask)
    assert torch.allclose(ours[mask], theirs[mask], atol=1e-5)


def test_a_wrong_checkpoint_is_one_line_naming_the_file(tmp_path):
    m = model()
    deep = tmp_path / "deep.pt"
    torch.save({f"uniter.{k}": v for k, v in tiny_bert(layers=3).state_dict().items()}, deep)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x80not a pickle")
    other = tmp_path / "other.pt"
    torch.save({"w": torch.zeros(2)}, other)
    empty = tmp_path / "empty"
    empty.mkdir()
    for path, says in ((deep, "holds 3 layers of width 32; the decoder config asks for 2 of 32"),
                       (corrupt, "not a readable checkpoint"), (other, "no BERT-layout encoder layers"),
                       (empty, "no model.safetensors or pytorch_model.bin"), (tmp_path / "nope.pt", "no such file")):
        with pytest.raises(SpomError) as e:
            load_encoder(m.single.encoder, str(path))
        assert str(path) in str(e.value) and says in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(SpomError, match="field 'decoder.init' is for the single_stream variant only"):
        DecoderConfig(init=str(deep))


def test_the_uniter_presets_have_uniters_sizes():
    for name, (d, heads, layers, ff) in {"uniter-base": (768, 12, 12, 3072), "uniter-large": (1024, 16, 24, 4096)}.items():
        dec = get_preset(name).decoder
        assert (dec.variant, dec.d_model, dec.n_heads, dec.enc_layers, dec.ff) == ("single_stream", d, heads, layers, ff)
        with torch.device("meta"):  # the size without allocating it
            m = LambdaRepformer(dec, TokenLayout.from_shapes(IMAGE, TEXT))
        encoder = sum(p.numel() for p in m.single.encoder.parameters())
        assert encoder == pytest.approx({"uniter-base": 85e6, "uniter-large": 302e6}[name], rel=0.01)  # BERT's layers


def test_spom_train_from_uniter_weights_says_so_and_the_checkpoint_stands_alone(tmp_path, capsys):
    data = write_synthetic(tmp_path / "data", counts=(("train", 16), ("valid", 6), ("test", 6)))
    weights = tmp_path / "uniter-tiny.pt"
    torch.save({f"uniter.{k}": v for k, v in tiny_bert().state_dict().items()}, weights)
    sizes = ["decoder.d_model=32", "decoder.n_heads=2", "decoder.enc_layers=2", "decoder.ff=64",
             "decoder.head_hidden=16", f"decoder.init={weights}", "train.epochs=2", "train.batch_size=8"]
    argv = ["train", "--data", data, "--out", tmp_path / "run", "--preset", "uniter-base", "--cache", tmp_path / "c"]
    for s in sizes:
        argv += ["--set", s]
    code, out, err = run(capsys, *argv)
    assert code == 0, err
    assert "model: UNITER-style single stream; decoder weights: 2 BERT-layout encoder layers (width 32) from" in out
    report = json.loads((tmp_path / "run/train_report.json").read_text())
    assert list(report["models"]) == ["single_stream"]  # the preset's own variant, not λ-Repformer
    assert str(weights) in report["models"]["single_stream"]["runs"][0]["decoder_weights"]
    weights.unlink()  # the checkpoint holds the weights: the init file is not read again
    pred = spom.load(tmp_path / "run")
    assert pred.preset.decoder.variant == "single_stream"
    card = (tmp_path / "run/checkpoint/README.md").read_text()
    assert "the UNITER-style single-stream baseline" in card and "decoder weights: 2 BERT-layout encoder layers" in card
    eps = read_dataset(data).split("test")
    probs = pred.predict_episodes(eps, progress=False)
    assert probs.shape == (6,) and ((0 <= probs) & (probs <= 1)).all()
    assert len(set(probs.round(6))) > 1


def test_without_weights_the_output_says_trained_from_scratch(tmp_path, capsys):
    data = write_synthetic(tmp_path / "data", counts=(("train", 12), ("valid", 4), ("test", 4)))
    argv = ["train", "--data", data, "--out", tmp_path / "run", "--cache", tmp_path / "c",
            "--set", "decoder.variant=single_stream", "--set", "decoder.d_model=32", "--set", "decoder.n_heads=2",
            "--set", "train.epochs=1", "--set", "train.batch_size=4"]
    code, out, err = run(capsys, *argv)
    assert code == 0, err
    assert "model: UNITER-style single stream; decoder weights: trained from scratch" in out
