import dataclasses
import json

import pytest
import torch

from spom.presets import Preset, get_preset
from spom.representation import TokenLayout
from spom.model.repformer import LambdaRepformer
from spom.errors import SpomError

IMAGE = {"e:pooled": (1, 1280), "e:grid": (196, 112)}
TEXT = {"t:tokens": (16, 384), "t:pooled": (1, 384)}


def _inputs(b=3):
    before = {s: torch.randn(b, *shape) for s, shape in IMAGE.items()}
    after = {s: torch.randn(b, *shape) for s, shape in IMAGE.items()}
    texts = {s: torch.randn(b, *shape) for s, shape in TEXT.items()}
    mask = torch.ones(b, 17, dtype=torch.bool)
    mask[:, 5:16] = False  # padding of a 5-token instruction
    return before, after, texts, mask


def test_paper_preset_is_the_published_decoder():
    p = get_preset("paper")
    d, t = p.decoder, p.train
    assert (d.d_model, d.n_heads, d.enc_layers, d.dec_layers, d.ff, d.dropout) == (512, 8, 4, 4, 2048, 0.4)
    assert (t.optimizer, t.lr, t.weight_decay, t.batch_size, t.epochs) == ("adam", 1e-6, 0.1, 32, 150)
    assert not d.token_embeddings and p.representation.grid_pool == 1
    m = LambdaRepformer(d, TokenLayout.from_shapes(IMAGE, TEXT))
    n = sum(x.numel() for x in m.parameters())
    assert 55e6 < n < 70e6  # docs/paper.md: ~64.7M in the public code, 64.0M here at its input widths
    assert m.contrast.encoder.layers[0].self_attn.num_heads == 8


@pytest.mark.parametrize("variant", ["contrastive", "after_only", "instruction_only"])
def test_variants_give_two_logits_and_ignore_padding(variant):
    import dataclasses

    cfg = dataclasses.replace(get_preset("offline").decoder, variant=variant)
    torch.manual_seed(0)
    m = LambdaRepformer(cfg, TokenLayout.from_shapes(IMAGE, TEXT)).eval()
    before, after, texts, mask = _inputs()
    out = m(before, after, texts, mask)
    assert out.shape == (3, 2) and torch.isfinite(out).all()
    texts2 = {s: t.clone() for s, t in texts.items()}
    texts2["t:tokens"][:, 5:] = 99.0  # padded positions must not matter
    assert torch.allclose(out, m(before, after, texts2, mask), atol=1e-5)
    before2 = {s: t + 1 for s, t in before.items()}
    changed = not torch.allclose(out, m(before2, after, texts, mask), atol=1e-5)
    assert changed == (variant == "contrastive")  # only the λ-Repformer looks at the before image


@pytest.mark.parametrize("variant", ["contrastive", "after_only", "instruction_only", "single_stream"])
def test_image_rows_ask_one_image_pair_several_instructions(variant):
    """Training's grounding hinge asks a success again with a swapped instruction: with
    image_rows, the image side runs once per pair and each instruction is decided on its row,
    the same logits as repeating the images."""
    cfg = dataclasses.replace(get_preset("offline").decoder, variant=variant)
    torch.manual_seed(0)
    m = LambdaRepformer(cfg, TokenLayout.from_shapes(IMAGE, TEXT)).eval()
    before, after, _, _ = _inputs(b=3)
    _, _, texts, mask = _inputs(b=5)
    rows = torch.tensor([0, 1, 2, 0, 2])  # samples 0 and 2 asked a second instruction
    repeated = m({k: t[rows] for k, t in before.items()}, {k: t[rows] for k, t in after.items()}, texts, mask)
    shared = m(before, after, texts, mask, rows)
    assert shared.shape == (5, 2)
    torch.testing.assert_close(shared, repeated, atol=1e-5, rtol=1e-5)
    if variant != "instruction_only":  # the rows matter: another pairing gives other logits
        assert not torch.allclose(m(before, after, texts, mask, torch.tensor([0, 1, 2, 1, 0])), repeated, atol=1e-4)


def test_explicit_difference_adds_a_change_signal_to_stage_one():
    import dataclasses

    # λ(after) + Linear(Δ) first; the offline preset's difference_only after
    with_diff = dataclasses.replace(get_preset("offline").decoder, explicit_difference=True, difference_only=False)
    torch.manual_seed(0)
    m = LambdaRepformer(with_diff, TokenLayout.from_shapes(IMAGE, TEXT)).eval()
    plain = LambdaRepformer(dataclasses.replace(with_diff, explicit_difference=False), TokenLayout.from_shapes(IMAGE, TEXT)).eval()
    state = {k: v for k, v in m.state_dict().items() if not k.startswith("difference.")}
    plain.load_state_dict(state)  # the same model apart from the difference layer
    inputs = _inputs()
    assert not torch.allclose(m(*inputs), plain(*inputs), atol=1e-5)
    torch.nn.init.zeros_(m.difference.weight)
    torch.nn.init.zeros_(m.difference.bias)
    assert torch.allclose(m(*inputs), plain(*inputs), atol=1e-5)  # tgt = λ(after) + Linear(Δ)
    before, after, texts, mask = inputs
    torch.nn.init.eye_(m.difference.weight)  # with before == after the difference term vanishes
    assert torch.allclose(m(after, after, texts, mask), plain(after, after, texts, mask), atol=1e-5)
    # difference_only: stage 1's target is the change alone: a pair whose before and after both
    # look different (features shifted alike) gives the target of the original pair
    only = LambdaRepformer(dataclasses.replace(with_diff, difference_only=True), TokenLayout.from_shapes(IMAGE, TEXT))
    only.load_state_dict(m.state_dict())
    torch.nn.init.normal_(only.difference.weight, std=0.1)
    only.eval()
    targets = []
    only.contrast.decoder.register_forward_pre_hook(lambda module, args: targets.append(args[0]))
    m.contrast.decoder.register_forward_pre_hook(lambda module, args: targets.append(args[0]))
    shifted = [{k: v + 0.5 for k, v in x.items()} for x in (before, after)]
    for model in (only, m):
        model(before, after, texts, mask)
        model(*shifted, texts, mask)
    assert torch.allclose(targets[0], targets[1], atol=1e-5)  # what changed: the same
    assert not torch.allclose(targets[2], targets[3], atol=1e-3)  # λ(after) + change: the look shows


def test_presets_and_config_round_trip():
    with pytest.raises(SpomError, match="unknown preset 'big'.*offline, paper"):
        get_preset("big")
    p = get_preset("offline")
    assert Preset.from_dict(json.loads(json.dumps(p.to_dict()))) == p
    d = p.to_dict()
    d["decoder"]["wings"] = 2
    with pytest.raises(SpomError, match="wings"):
        Preset.from_dict(d)


@pytest.mark.parametrize("explicit_difference,difference_only", [(False, False), (True, False), (True, True)])
def test_forward_is_the_stock_transformers_to_the_bit_in_training(explicit_difference, difference_only):
    """forward = decide(context(...)) must do what the two stock nn.Transformer stages do, in the
    same order: the same loss and the same gradients bit for bit (gradient sums depend on the
    order of operations), so a seed trains the same model as before the split."""
    import copy

    cfg = dataclasses.replace(get_preset("offline").decoder, explicit_difference=explicit_difference,
                              difference_only=difference_only)
    torch.manual_seed(0)
    m = LambdaRepformer(cfg, TokenLayout.from_shapes(IMAGE, TEXT)).train()
    ref = copy.deepcopy(m)
    before, after, texts, mask = _inputs(b=8)

    def stock(model):
        lang, pad = model.text(texts), ~mask
        hb, ha = model.image(before), model.image(after)
        if model.difference is not None:  # the change alone, or added to the after image
            ha = model.difference(ha - hb) if difference_only else ha + model.difference(ha - hb)
        h = model.contrast(src=hb, tgt=ha)
        h = model.align(src=lang, tgt=h, src_key_padding_mask=pad, memory_key_padding_mask=pad)
        return model.head(model.pool(h))

    y = torch.arange(8) % 2
    torch.manual_seed(5)
    want = torch.nn.functional.cross_entropy(stock(ref), y)
    want.backward()
    torch.manual_seed(5)
    got = torch.nn.functional.cross_entropy(m(before, after, texts, mask), y)
    got.backward()
    assert torch.equal(got, want)
    for (name, p), (_, q) in zip(m.named_parameters(), ref.named_parameters()):
        assert p.grad is None and q.grad is None or torch.equal(p.grad, q.grad), name
