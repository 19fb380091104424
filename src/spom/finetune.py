"""Unfrozen image backbones: end-to-end fine-tuning with the decoder (the paper's unfrozen table).

A fine-tuned backbone has no feature cache. Its images enter the FeatureTable as preprocessed
pixels ("pixels:<backbone>", computed once per image), and FineTuned runs the backbone on them
inside the forward pass, so the loss trains it too, at TrainConfig.backbone_lr. The decoder is the
frozen path's LambdaRepformer, unchanged; the checkpoint's model.safetensors holds both
("decoder.*" and "nets.*"), and spom.load rebuilds the same module, so predict sees the
fine-tuned weights.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from spom.backbones import Backbone
from spom.encoders.representation import RepresentationConfig, split_source
from spom.errors import SpomError
from spom.features.table import PIXELS, _pool_grid
from spom.model.config import Preset
from spom.model.repformer import LambdaRepformer, _key


def check_unfreeze(rep: RepresentationConfig, names: list[str], get) -> None:
    """One-line error unless every name is a trainable image backbone of rep (get: name → Backbone)."""
    image = rep.image_backbones()
    for name in names:
        if name not in image:
            raise SpomError(f"--unfreeze {name}: not an image backbone of this representation "
                            f"(its image backbones: {', '.join(image) or 'none'})")
        if not get(name).trainable:
            raise SpomError(f"backbone {name!r} cannot be unfrozen: it gives frozen features only "
                            "(no preprocess / forward_batch for training)")


def cost_warning(names: list[str], n_train: int, n_valid: int, epochs: int, seeds: int) -> str:
    per_epoch = 2 * (n_train + n_valid)  # before + after, training and validation passes
    return (f"warning: fine-tuning {', '.join(names)} end to end, no feature cache: every epoch "
            f"re-encodes every image (~{per_epoch} images an epoch, {per_epoch * epochs * seeds} in all "
            f"over {epochs} epochs × {seeds} seed(s)); far slower than frozen training")


def representations(preset: Preset) -> dict:
    """What a model used (RepresentationConfig.used) plus the backbones it fine-tuned."""
    used = preset.representation.used()
    if preset.train.unfreeze:
        used["fine_tuned"] = list(preset.train.unfreeze)
    return used


def decoder_shapes(table_shapes: dict, rep: RepresentationConfig, backbones: dict[str, Backbone]) -> dict:
    """The FeatureTable's image shapes with each pixels entry replaced, in place, by the shapes
    of the sources its backbone feeds: the token order of the frozen path."""
    out = {}
    for key, shape in table_shapes.items():
        if not key.startswith(PIXELS):
            out[key] = shape
            continue
        name = key[len(PIXELS):]
        for src in rep.image_sources():
            bb, output = split_source(src)
            if bb == name:
                tokens, dim = backbones[name].outputs[output]
                if output == "grid" and rep.grid_pool > 1:
                    tokens = math.ceil(math.isqrt(tokens) / rep.grid_pool) ** 2
                out[src] = (tokens, dim)
    return out


class FineTuned(nn.Module):
    """Backbones (on pixels) + LambdaRepformer, trained as one model."""

    def __init__(self, decoder: LambdaRepformer, rep: RepresentationConfig, backbones: dict[str, Backbone]):
        super().__init__()
        self.decoder = decoder
        self.backbones = backbones
        self.nets = nn.ModuleDict({_key(n): bb.net for n, bb in backbones.items()})
        self.grid_pool = rep.grid_pool
        self.sources = {n: [(s, split_source(s)[1]) for s in rep.image_sources() if split_source(s)[0] == n]
                        for n in backbones}
        self.image_shapes, self.text_shapes = decoder.image_shapes, decoder.text_shapes

    def train(self, mode: bool = True) -> "FineTuned":
        # The backbones keep their pretrained BatchNorm statistics: batches of 32 (or fewer) are
        # too small to re-estimate them, so the backbones always run in eval mode.
        super().train(mode)
        self.nets.eval()
        return self

    def param_groups(self, lr: float, weight_decay: float, backbone_lr: float) -> list[dict]:
        # No weight decay on the backbones: it would pull pretrained weights towards zero.
        return [{"params": self.decoder.parameters(), "lr": lr, "weight_decay": weight_decay},
                {"params": self.nets.parameters(), "lr": backbone_lr, "weight_decay": 0.0}]

    def forward(self, before: dict, after: dict, texts: dict, text_mask: torch.Tensor) -> torch.Tensor:
        before, after = dict(before), dict(after)
        for name, bb in self.backbones.items():
            key = PIXELS + name
            n = len(before[key])
            out = bb.forward_batch(torch.cat([before.pop(key), after.pop(key)]).float())  # one pass for both
            for src, output in self.sources[name]:
                t = _pool_grid(out[output], self.grid_pool) if output == "grid" else out[output]
                before[src], after[src] = t[:n], t[n:]
        return self.decoder(before, after, texts, text_mask)
