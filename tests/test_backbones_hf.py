"""The paper's backbone families, loaded exactly as a user's model id or folder is: tiny random
models built from a config and saved in the real distribution format (tests/tiny_models.py).
Each family is checked against its own reference (the transformers model and image processor;
for CLIP ResNet, OpenAI's key layout and CLIP's preprocessing)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from spom.backbones import create_backbone
from spom.errors import SpomError
from tiny_models import (make_dinov2, make_hf_clip, make_siglip, make_vit, save_clip_resnet, sample_images,
                         tiny_clip_resnet_state_dict)

TEXTS = ["open the drawer", "close the door", "pick up the red block in the drawer"]


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny-models")
    return {"vit": make_vit(root / "vit"), "dinov2": make_dinov2(root / "dinov2"),
            "clip": make_hf_clip(root / "clip"), "siglip": make_siglip(root / "siglip")}


def _processor(folder):
    from transformers import AutoImageProcessor

    return AutoImageProcessor.from_pretrained(folder)  # the family's own processor (PIL backend here)


def _pixels(folder, images):
    return _processor(folder)(images, return_tensors="pt")["pixel_values"]


def test_vit_cls_and_grid_match_the_transformers_model(models):
    from transformers import ViTModel

    bb = create_backbone(f"hf-vit:{models['vit']}")
    assert bb.kind == "image" and bb.outputs == {"cls": (1, 32), "grid": (16, 32)}
    images = sample_images()
    assert torch.allclose(bb.preprocess(images), _pixels(models["vit"], images), atol=1e-6)
    out = bb.encode(images)
    assert out["cls"].shape == (3, 1, 32) and out["grid"].shape == (3, 16, 32)
    ref = ViTModel.from_pretrained(models["vit"]).eval()(pixel_values=_pixels(models["vit"], images))
    assert torch.allclose(out["cls"][:, 0], ref.last_hidden_state[:, 0], atol=1e-5)
    assert torch.equal(bb.encode(images)["cls"], out["cls"])  # deterministic


def test_dinov2_uses_its_processor_settings(models, tmp_path):
    from transformers import Dinov2Model

    bb = create_backbone(f"hf-dinov2:{models['dinov2']}")
    assert bb.outputs == {"cls": (1, 32), "grid": (16, 32)}  # 56 px crop / patch 14
    images = sample_images()
    assert torch.allclose(bb.preprocess(images), _pixels(models["dinov2"], images), atol=1e-6)
    ref = Dinov2Model.from_pretrained(models["dinov2"]).eval()(pixel_values=_pixels(models["dinov2"], images))
    assert torch.allclose(bb.encode(images)["cls"][:, 0], ref.pooler_output, atol=1e-5)
    # Saved without a processor: facebook/dinov2-*'s own (shorter side 256, center crop 224).
    bare = create_backbone(f"hf-dinov2:{make_dinov2(tmp_path / 'bare', processor=False)}")
    settings = bare.processor.to_dict()
    assert settings["size"] == {"shortest_edge": 256} and settings["crop_size"] == {"height": 224, "width": 224}
    assert bare.outputs["grid"] == (256, 32) and bare.id.endswith("@224x224-bicubic-" + bare.id[-8:])
    assert bare.id != bb.id  # the preprocessing is part of the cache key
    assert bare.preprocess(images).shape == (3, 3, 224, 224)


@pytest.mark.parametrize("family, make, settings", [
    ("hf-vit", make_vit, {"do_normalize": False}),
    ("hf-dinov2", make_dinov2, {"do_resize": False}),  # center crop 56 only
    ("hf-clip", make_hf_clip, {"do_center_crop": False, "size": {"height": 32, "width": 32}}),
    ("hf-siglip", make_siglip, {"do_rescale": False, "do_normalize": False}),
])
def test_processor_settings_that_turn_a_step_off_are_followed(family, make, settings, tmp_path):
    """A preprocessor_config.json that turns a step off is preprocessed as its transformers
    processor does, and names a different backbone id than the family's usual settings."""
    folder = make(tmp_path / "model")
    usual = create_backbone(f"{family}:{folder}")
    config = json.loads((folder / "preprocessor_config.json").read_text())
    (folder / "preprocessor_config.json").write_text(json.dumps({**config, **settings}))
    bb = create_backbone(f"{family}:{folder}")
    rng = np.random.default_rng(3)
    images = [rng.integers(0, 256, (64 + 8 * i, 72, 3), dtype=np.uint8) for i in range(2)]
    want = _pixels(folder, images).float()
    got = bb.preprocess(images)
    assert got.dtype == torch.float32 and got.shape == want.shape and torch.allclose(got, want, atol=1e-6)
    assert not (got.shape == usual.preprocess(images).shape and torch.allclose(got, usual.preprocess(images)))
    assert bb.id != usual.id
    bb.encode(images)  # the model takes them


def test_hf_clip_image_and_text_embeddings_are_clipmodels(models):
    from transformers import CLIPModel, CLIPTokenizer

    folder = models["clip"]
    image, text = create_backbone(f"hf-clip:{folder}"), create_backbone(f"hf-clip-text:{folder}")
    assert image.outputs == {"pooled": (1, 24)} and text.kind == "text" and text.outputs == {"pooled": (1, 24)}
    images = sample_images()
    assert torch.allclose(image.preprocess(images), _pixels(folder, images), atol=1e-6)
    ref = CLIPModel.from_pretrained(folder).eval()
    with torch.no_grad():
        want_img = ref.get_image_features(pixel_values=_pixels(folder, images)).pooler_output
        enc = CLIPTokenizer.from_pretrained(folder)(TEXTS, padding=True, return_tensors="pt")
        want_txt = ref.get_text_features(**enc).pooler_output
    assert torch.allclose(image.encode(images)["pooled"][:, 0], want_img, atol=1e-5)
    got = text.encode(TEXTS)["pooled"][:, 0]
    assert torch.allclose(got, want_txt, atol=1e-5)
    assert torch.allclose(text.encode(TEXTS[:1])["pooled"][:, 0], got[:1], atol=1e-5)  # batch-independent


def test_siglip_image_and_text_embeddings_are_siglipmodels(models):
    from transformers import AutoTokenizer, SiglipModel

    folder = models["siglip"]
    image, text = create_backbone(f"hf-siglip:{folder}"), create_backbone(f"hf-siglip-text:{folder}")
    assert image.outputs == {"pooled": (1, 32)} and text.outputs == {"pooled": (1, 32)}
    images = sample_images()
    assert torch.allclose(image.preprocess(images), _pixels(folder, images), atol=1e-6)
    ref = SiglipModel.from_pretrained(folder).eval()
    with torch.no_grad():
        want_img = ref.get_image_features(pixel_values=_pixels(folder, images)).pooler_output
        ids = AutoTokenizer.from_pretrained(folder)(TEXTS, padding="max_length", max_length=12,
                                                    return_tensors="pt")["input_ids"]
        want_txt = ref.get_text_features(input_ids=ids).pooler_output
    assert torch.allclose(image.encode(images)["pooled"][:, 0], want_img, atol=1e-5)
    assert torch.allclose(text.encode(TEXTS)["pooled"][:, 0], want_txt, atol=1e-5)


def test_bert_pooler_output_and_token_budget(tmp_path):
    from transformers import BertModel, BertTokenizerFast

    from test_text_encoders import make_tiny_bert

    folder = make_tiny_bert(tmp_path / "bert")
    short, long = create_backbone(f"hf-text:{folder}"), create_backbone(f"hf-text:{folder}@128")
    assert short.outputs["pooler"] == (1, 32) and long.outputs["tokens"] == (128, 32) and short.id != long.id
    enc = BertTokenizerFast.from_pretrained(folder)(TEXTS, padding="max_length", max_length=16, truncation=True,
                                                   return_tensors="pt")
    with torch.no_grad():
        want = BertModel.from_pretrained(folder).eval()(**enc).pooler_output
    assert torch.allclose(short.encode(TEXTS)["pooler"][:, 0], want, atol=1e-5)
    # At 16 tokens as for instructions; a 128-token narrative budget keeps what 16 would cut.
    narrative = " ".join(["open the drawer"] * 10)
    assert not torch.allclose(short.encode([narrative])["pooler"], long.encode([narrative])["pooler"])


# ---- CLIP ResNet (OpenAI weights) ----------------------------------------------------------------

# Parameter names of OpenAI's RN101.pt state_dict() / open_clip's RN101 (written out here, not
# taken from spom, so a renamed layer fails the test).
REAL_KEYS = [
    "visual.conv1.weight", "visual.bn1.running_var", "visual.conv3.weight", "visual.bn3.bias",
    "visual.layer1.0.conv1.weight", "visual.layer1.0.bn2.weight", "visual.layer1.0.conv3.weight",
    "visual.layer1.0.downsample.0.weight", "visual.layer1.0.downsample.1.running_mean",
    "visual.layer3.1.bn3.weight", "visual.layer4.0.downsample.0.weight",
    "visual.attnpool.positional_embedding", "visual.attnpool.q_proj.weight", "visual.attnpool.k_proj.bias",
    "visual.attnpool.v_proj.weight", "visual.attnpool.c_proj.weight",
    "token_embedding.weight", "positional_embedding", "transformer.resblocks.0.attn.in_proj_weight",
    "transformer.resblocks.0.attn.out_proj.bias", "transformer.resblocks.0.ln_1.weight",
    "transformer.resblocks.0.mlp.c_fc.weight", "transformer.resblocks.0.mlp.c_proj.bias",
    "transformer.resblocks.0.ln_2.bias", "ln_final.weight", "text_projection", "logit_scale",
]


def test_clip_resnet_state_dict_has_openai_layout():
    sd = tiny_clip_resnet_state_dict()
    assert set(REAL_KEYS) <= set(sd)
    allowed = ("visual.conv", "visual.bn", "visual.layer", "visual.attnpool.", "token_embedding.", "transformer.resblocks.",
               "ln_final.", "positional_embedding", "text_projection", "logit_scale")
    assert all(k.startswith(allowed) for k in sd)


@pytest.fixture(scope="module")
def clip_rn(tmp_path_factory):
    root = tmp_path_factory.mktemp("clip-rn")
    return {fmt: save_clip_resnet(root / fmt, fmt) for fmt in ("open_clip_bin", "safetensors", "torchscript")}


def test_clip_resnet_pooled_and_layer3_grid_from_every_checkpoint_format(clip_rn):
    images = sample_images()
    # A folder (open_clip's file names), a .safetensors file, OpenAI's TorchScript archive.
    bbs = [create_backbone(f"clip-rn:{clip_rn['open_clip_bin'].parent}"),
           create_backbone(f"clip-rn:{clip_rn['safetensors']}"), create_backbone(f"clip-rn:{clip_rn['torchscript']}")]
    bb = bbs[0]
    # 64 px: layer3 is at stride 16 → 4×4 tokens of 16·width channels; attention pool → embed_dim.
    assert bb.kind == "image" and bb.outputs == {"pooled": (1, 16), "grid": (16, 128)}
    out = [b.encode(images) for b in bbs]
    assert out[0]["pooled"].shape == (3, 1, 16) and out[0]["grid"].shape == (3, 16, 128)
    for o in out[1:]:
        assert all(torch.allclose(o[k], out[0][k], atol=1e-5) for k in ("pooled", "grid"))
    assert torch.equal(bb.encode(images)["grid"], out[0]["grid"])
    # The pooled embedding is the attention pool of layer4(layer3 grid), not a copy of it.
    grid_map = out[0]["grid"].transpose(1, 2).reshape(3, 128, 4, 4)
    with torch.no_grad():
        pooled = bb.net.visual.attnpool(bb.net.visual.layer4(grid_map))
    assert torch.allclose(pooled, out[0]["pooled"][:, 0], atol=1e-5)


def test_clip_resnet_preprocessing_is_clips(clip_rn):
    from transformers import CLIPImageProcessorPil

    bb = create_backbone(f"clip-rn:{clip_rn['open_clip_bin']}")
    proc = CLIPImageProcessorPil(size={"shortest_edge": 64}, crop_size={"height": 64, "width": 64})
    images = sample_images()
    even = [images[0], images[2]]  # crop margins where floor and round agree
    assert torch.allclose(bb.preprocess(even), proc(even, return_tensors="pt")["pixel_values"], atol=1e-6)
    # 75×64: an 11-pixel margin; torchvision's CenterCrop (OpenAI CLIP) starts at round(5.5) = 6.
    x = bb.preprocess([images[1]])[0]
    rows = (images[1][6:70].astype(np.float32) / 255 - np.array([0.48145466, 0.4578275, 0.40821073])) \
        / np.array([0.26862954, 0.26130258, 0.27577711])
    assert torch.allclose(x, torch.from_numpy(rows).permute(2, 0, 1).float(), atol=1e-5)


# Golden outputs of the tiny CLIP ResNet (tiny_models: fixed seed) on sample_images() and TEXTS,
# recorded from the pre-refactor implementation at commit cd95ec4 (spom/encoders/clip_resnet.py
# and imageprep.py), so any change of the hand-written preprocessing or of either tower shows.
GOLDEN_PREP_SUMS = [2333.4426472375635, 2198.6947454682086, 2314.6293716781074]
GOLDEN_POOLED = [[0.15542112290859222, -0.27261248230934143, 0.09831821918487549],  # channels 1, 8, 12
                 [0.15542557835578918, -0.27262741327285767, 0.09832248091697693],
                 [0.1554124653339386, -0.27261584997177124, 0.09833227097988129]]
GOLDEN_GRID = [[0.3853038549423218, 0.1698642373085022, 0.2212325483560562, 0.23611173033714294],
               [0.38531947135925293, 0.17070111632347107, 0.22200031578540802, 0.2365841269493103],
               [0.38537347316741943, 0.16958938539028168, 0.22108767926692963, 0.23573078215122223]]
GOLDEN_GRID_AT = ((5, 1), (6, 97), (6, 64), (11, 123))  # (token, channel)
GOLDEN_GRID_SUMS = [271.2600352399313, 271.2807722169673, 271.27011264395696]
GOLDEN_TEXT = [[0.9261199235916138, 3.356086254119873, -0.0298377126455307, 0.7103148102760315],  # channels 0-3
               [0.8261298537254333, 3.4246511459350586, -0.052660807967185974, 0.8281142711639404],
               [0.7122354507446289, 3.503051280975342, -0.16255784034729004, 0.6433051824569702]]


def test_clip_resnet_golden_outputs(clip_rn):
    folder = clip_rn["open_clip_bin"].parent
    image, text = create_backbone(f"clip-rn:{folder}"), create_backbone(f"clip-rn-text:{folder}")
    # The ids key cached features: unchanged too.
    assert image.id == f"clip-rn:{folder}@64x64-bicubic-7a5d90e3" and text.id == f"clip-rn-text:{folder}@tok16"
    images = sample_images()
    x = image.preprocess(images)
    assert [float(x[b].sum(dtype=torch.float64)) for b in range(3)] == pytest.approx(GOLDEN_PREP_SUMS, abs=1e-3)
    out = image.encode(images)
    # The tiny random net's image outputs differ between images by ~1e-4: compared at 1e-5.
    pooled = [[float(out["pooled"][b, 0, c]) for c in (1, 8, 12)] for b in range(3)]
    grid = [[float(out["grid"][b, t, c]) for t, c in GOLDEN_GRID_AT] for b in range(3)]
    for got, want in ((pooled, GOLDEN_POOLED), (grid, GOLDEN_GRID)):
        assert np.allclose(got, want, rtol=0, atol=1e-5), (got, want)
    assert [float(out["grid"][b].sum(dtype=torch.float64)) for b in range(3)] == pytest.approx(GOLDEN_GRID_SUMS, abs=1e-3)
    emb = text.encode(TEXTS)["pooled"]
    assert np.allclose([[float(emb[b, 0, c]) for c in range(4)] for b in range(3)], GOLDEN_TEXT, rtol=1e-4, atol=1e-4)


def test_clip_resnet_text_with_both_tokenizer_layouts(clip_rn, tmp_path):
    hf = create_backbone(f"clip-rn-text:{clip_rn['open_clip_bin']}")
    assert hf.kind == "text" and hf.outputs == {"pooled": (1, 16)}
    ids = hf.tokenizer("open the drawer")["input_ids"]
    assert ids[0] == hf.tokenizer.bos_token_id and ids[-1] == hf.tokenizer.eos_token_id and len(ids) == 5
    openai = save_clip_resnet(tmp_path / "openai", "torchscript", tokenizer="openai")
    gz = create_backbone(f"clip-rn-text:{openai}")
    a, b = hf.encode(TEXTS)["pooled"], gz.encode(TEXTS)["pooled"]
    assert a.shape == (3, 1, 16) and torch.allclose(a, b, atol=1e-5)
    assert not torch.allclose(a[0], a[1])
    # The embedding is read at the end-of-text token: padding after it changes nothing, so the
    # batch's longest text sets the length and the result is OpenAI's full-context one.
    assert torch.allclose(hf.encode(TEXTS[:1])["pooled"], a[:1], atol=1e-5)
    enc = hf.tokenizer(TEXTS, padding="max_length", max_length=16, return_tensors="pt")
    with torch.no_grad():
        full = hf.model.encode_text(enc["input_ids"], enc["attention_mask"].sum(1) - 1)
    assert torch.allclose(full[:, None], a, atol=1e-5)


def test_clip_resnet_missing_pieces_say_what_to_provide(tmp_path):
    with pytest.raises(SpomError, match=r"CLIP checkpoint '.*nothing\.pt' does not exist"):
        create_backbone(f"clip-rn:{tmp_path / 'nothing.pt'}")
    bare = save_clip_resnet(tmp_path / "bare", tokenizer=None)
    create_backbone(f"clip-rn:{bare}")  # images need no tokenizer
    with pytest.raises(SpomError, match=r"CLIP tokenizer .* vocab\.json and merges\.txt .*bpe_simple_vocab_16e6"):
        create_backbone(f"clip-rn-text:{bare}")
    (tmp_path / "junk.bin").write_bytes(b"not a checkpoint")
    with pytest.raises(SpomError, match="junk.bin"):
        create_backbone(f"clip-rn:{tmp_path / 'junk.bin'}")


@pytest.mark.parametrize("prefix", ["hf-vit", "hf-dinov2", "hf-clip", "hf-clip-text", "hf-siglip", "hf-siglip-text"])
def test_missing_local_folder_says_how_to_provide_it(prefix, tmp_path):
    with pytest.raises(SpomError, match=rf"'{tmp_path}/gone' could not be loaded .*HF_HOME.*'{prefix}:/path/to/folder'"):
        create_backbone(f"{prefix}:{tmp_path / 'gone'}")


def test_another_familys_checkpoint_is_refused(models):
    with pytest.raises(SpomError, match=r"is a 'dinov2' model, not a ViT model"):
        create_backbone(f"hf-vit:{models['dinov2']}")
    with pytest.raises(SpomError, match=r"is a 'clip' model, not a SigLIP model"):
        create_backbone(f"hf-siglip-text:{models['clip']}")


def test_paper_models_not_cached_offline_name_the_model_id(tmp_path):
    """The fixed names resolve to the real hub ids; offline and not cached → one line each."""
    code = ("from spom.backbones import create_backbone\nfrom spom.errors import SpomError\n"
            "for name in ['vit-b16-in21k', 'dinov2-large', 'clip-rn101', 'clip-rn101-text', 'bert-base-uncased']:\n"
            "    try:\n        create_backbone(name)\n    except SpomError as e:\n        print(e)\n")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "empty-hf-home"),
           "CLIP_CACHE": str(tmp_path / "no-clip-cache")}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    lines = r.stdout.strip().splitlines()
    ids = ["google/vit-base-patch16-224-in21k", "facebook/dinov2-large", "timm/resnet101_clip.openai",
           "timm/resnet101_clip.openai", "bert-base-uncased"]
    assert len(lines) == len(ids), r.stdout + r.stderr
    for line, model_id in zip(lines, ids):
        assert repr(model_id) in line and "HF_HOME" in line and ("local folder" in line or "checkpoint file" in line)
