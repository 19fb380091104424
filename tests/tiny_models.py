"""Tiny random models of every backbone family, saved the way the real ones are distributed
(save_pretrained folders with their image processor / tokenizer; CLIP ResNet state dicts in the
OpenAI / open_clip key layout), so the tests load them through exactly the user's code path."""

from __future__ import annotations

import gzip
import json

import numpy as np
import torch

WORDS = ["open", "close", "the", "drawer", "door", "pick", "up", "red", "block", "in", "image"]


def sample_images():
    """Robot-camera-like inputs: different sizes and aspect ratios in one batch."""
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), rng.integers(0, 256, (75, 64, 3), dtype=np.uint8),
            rng.integers(0, 256, (40, 40, 3), dtype=np.uint8)]


def _small(**extra):
    return dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64, **extra)


def make_vit(folder):
    from transformers import ViTConfig, ViTImageProcessorPil, ViTModel

    torch.manual_seed(0)
    ViTModel(ViTConfig(image_size=32, patch_size=8, **_small())).save_pretrained(folder)
    ViTImageProcessorPil(size={"height": 32, "width": 32}).save_pretrained(folder)
    return folder


def make_dinov2(folder, processor: bool = True):
    from transformers import BitImageProcessorPil, Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    Dinov2Model(Dinov2Config(image_size=28, patch_size=14, hidden_size=32, num_hidden_layers=2,
                             num_attention_heads=2, mlp_ratio=2)).save_pretrained(folder)
    if processor:  # facebook/dinov2-*'s settings, scaled down: shorter side 64, crop 56
        BitImageProcessorPil(size={"shortest_edge": 64}, crop_size={"height": 56, "width": 56}, resample=3,
                             image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225]).save_pretrained(folder)
    return folder


def byte_alphabet() -> list[str]:
    from spom.backbones.clip_resnet import _bytes_to_unicode

    return list(_bytes_to_unicode().values())


def openai_bpe_merges() -> list[tuple[str, str]]:
    """Merges building WORDS, as lines of OpenAI's bpe_simple_vocab_16e6.txt.gz would."""
    merges = []
    for w in WORDS:
        parts = list(w[:-1]) + [w[-1] + "</w>"]
        while len(parts) > 1:
            merges.append((parts[0], parts[1]))
            parts = [parts[0] + parts[1]] + parts[2:]
    return list(dict.fromkeys(merges))


def write_clip_tokenizer(folder, style: str = "hf"):
    """CLIP's BPE tokenizer: "hf" = vocab.json + merges.txt (hub layout), "openai" = the gz merges file."""
    folder.mkdir(parents=True, exist_ok=True)
    merges = openai_bpe_merges()
    if style == "openai":
        lines = ["#version: 0.2"] + [" ".join(m) for m in merges]
        with gzip.open(folder / "bpe_simple_vocab_16e6.txt.gz", "wt", encoding="utf-8") as f:
            f.write("\n".join(lines) + "\n")
        return folder
    alphabet = byte_alphabet()
    vocab = alphabet + [c + "</w>" for c in alphabet] + ["".join(m) for m in merges]
    vocab += ["<|startoftext|>", "<|endoftext|>"]
    (folder / "vocab.json").write_text(json.dumps({t: i for i, t in enumerate(vocab)}))
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(" ".join(m) for m in merges) + "\n")
    return folder


def clip_vocab_size() -> int:
    return 512 + len(openai_bpe_merges()) + 2


def make_hf_clip(folder):
    from transformers import CLIPConfig, CLIPImageProcessorPil, CLIPModel, CLIPTokenizer

    write_clip_tokenizer(folder)
    tok = CLIPTokenizer.from_pretrained(folder)
    torch.manual_seed(0)
    cfg = CLIPConfig(text_config=_small(vocab_size=clip_vocab_size(), max_position_embeddings=16,
                                        bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id,
                                        pad_token_id=tok.pad_token_id),
                     vision_config=_small(image_size=32, patch_size=8), projection_dim=24)
    CLIPModel(cfg).save_pretrained(folder)
    tok.save_pretrained(folder)
    CLIPImageProcessorPil(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32}).save_pretrained(folder)
    return folder


def make_siglip(folder):
    from transformers import SiglipConfig, SiglipImageProcessorPil, SiglipModel

    from test_text_encoders import make_tiny_bert

    make_tiny_bert(folder)  # a word-piece tokenizer (real SigLIP's is SentencePiece; any works here)
    torch.manual_seed(0)
    cfg = SiglipConfig(text_config=_small(vocab_size=16, max_position_embeddings=12),
                       vision_config=_small(image_size=32, patch_size=8))
    SiglipModel(cfg).save_pretrained(folder)
    SiglipImageProcessorPil(size={"height": 32, "width": 32}).save_pretrained(folder)
    return folder


def tiny_clip_resnet_state_dict() -> dict:
    """A random CLIP ResNet (1-2 blocks a stage, width 8, 64 px; a 1-layer text transformer) as
    OpenAI's / open_clip's CLIP holds it, BatchNorm statistics randomised so they matter."""
    from spom.backbones.clip_resnet import CLIPResNet, CLIPResNetConfig

    torch.manual_seed(0)
    cfg = CLIPResNetConfig(embed_dim=16, image_resolution=64, vision_layers=(1, 1, 2, 1), vision_width=8,
                           context_length=16, vocab_size=clip_vocab_size(), text_width=64, text_heads=1,
                           text_layers=1)
    sd = CLIPResNet(cfg).state_dict()
    for k, v in sd.items():
        if k.endswith("running_var"):
            v.uniform_(0.5, 2.0)
        elif k.endswith("running_mean") or k.endswith("bn3.weight"):
            v.normal_(0, 0.3)
    sd["logit_scale"] = torch.tensor(4.6052)  # in every real checkpoint, unused for features
    return sd


def save_clip_resnet(folder, fmt: str = "open_clip_bin", tokenizer: str | None = "hf"):
    """fmt: open_clip_bin (open_clip_pytorch_model.bin), safetensors (open_clip_model.safetensors)
    or torchscript (RN101.pt-like TorchScript archive). Returns the checkpoint path."""
    import warnings

    from spom.backbones.clip_resnet import CLIPResNet, CLIPResNetConfig

    folder.mkdir(parents=True, exist_ok=True)
    sd = tiny_clip_resnet_state_dict()
    if fmt == "open_clip_bin":
        path = folder / "open_clip_pytorch_model.bin"
        torch.save(sd, path)
    elif fmt == "safetensors":
        from safetensors.torch import save_file

        path = folder / "open_clip_model.safetensors"
        save_file({k: v.contiguous() for k, v in sd.items()}, str(path))
    else:
        path = folder / "RN101.pt"
        model = CLIPResNet(CLIPResNetConfig.from_state_dict(sd)).eval()
        model.load_towers(sd)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.jit.save(torch.jit.trace_module(model, {"encode_image": torch.randn(1, 3, 64, 64)}), str(path))
    if tokenizer:
        write_clip_tokenizer(folder, tokenizer)
    return path
