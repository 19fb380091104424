"""A seed ensemble: the models of one recipe's seeds, their calibrated P(success) averaged.

On held-out splits a recipe's seeds spread by 10 points or more (README "Seeds, not only
episodes"); their mean P(success) is steadier and better than a typical seed's, at the cost of a
decoder pass per member (the features, the expensive part, are shared). Its own temperature is
fitted on validation like any model's, over the averaged probabilities.

Saved as one checkpoint (format version 3: config.json + model.safetensors, the members' weights
under `members.<i>.`), so it loads, pushes to the Hub and serves like a single model.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from spom.errors import SpomError, require
from spom.model.pretrained import PretrainedModel, read_config, resolve
from spom.model.repformer import DESCRIBED, DecoderConfig, LambdaRepformer
from spom.representation.layout import TokenLayout

ENSEMBLE_FORMAT_VERSION = 3
MAX_MEMBERS = 64  # a config asking for more is not one spom wrote


class SeedEnsemble(PretrainedModel):
    config_class = DecoderConfig
    format_version = ENSEMBLE_FORMAT_VERSION

    def __init__(self, cfg: DecoderConfig, layout: TokenLayout, members: int):
        super().__init__()
        if layout.fine_tuned:  # each member would carry its own copy of the backbone's weights
            raise SpomError(f"a seed ensemble of fine-tuned backbones ({', '.join(layout.fine_tuned)}) is not supported")
        self.cfg, self.layout = cfg, layout
        self.members = nn.ModuleList(LambdaRepformer(cfg, layout) for _ in range(members))
        self.register_buffer("temperatures", torch.ones(members))  # each member's own calibration

    @classmethod
    def of(cls, models: list[LambdaRepformer], temperatures: list[float]) -> "SeedEnsemble":
        """The ensemble of trained models of one recipe (same decoder config and token layout)."""
        require(len(models) >= 2, "ensemble", "needs at least two models", len(models))
        first = models[0]
        for m in models[1:]:
            if m.cfg != first.cfg or m.layout.to_dict() != first.layout.to_dict():
                raise SpomError("ensemble: its models differ in decoder config or token layout")
        ens = cls(first.cfg, first.layout, len(models))
        for member, m in zip(ens.members, models):
            member.load_state_dict(m.state_dict())
            member.decoder_weights = m.decoder_weights
        ens.temperatures.copy_(torch.tensor(temperatures, dtype=torch.float32))
        return ens.to(first.device).eval()

    @classmethod
    def build(cls, decoder: DecoderConfig, layout: TokenLayout, backbones: dict, config: dict) -> "SeedEnsemble":
        members = (config.get("ensemble") or {}).get("members")
        require(isinstance(members, int) and not isinstance(members, bool) and 2 <= members <= MAX_MEMBERS,
                "ensemble.members", f"must be an integer from 2 to {MAX_MEMBERS}", members)
        return cls(decoder, layout, members)

    @property
    def description(self) -> str:
        return f"{DESCRIBED[self.cfg.variant]}, an ensemble of {len(self.members)} seeds (mean calibrated P(success))"

    @property
    def device(self) -> torch.device:
        return self.temperatures.device

    def _combine(self, logits: list[torch.Tensor]) -> torch.Tensor:
        """log of the members' mean calibrated probabilities: logits whose softmax is that mean."""
        p = torch.stack([torch.softmax(z.float() / t, dim=-1) for z, t in zip(logits, self.temperatures)]).mean(0)
        return torch.log(p.clamp_min(1e-12))

    def forward(self, before: dict, after: dict, texts: dict, text_mask: torch.Tensor,
                image_rows: torch.Tensor | None = None) -> torch.Tensor:
        return self._combine([m(before, after, texts, text_mask, image_rows) for m in self.members])

    def context(self, before: dict, texts: dict, text_mask: torch.Tensor, memories: bool = False) -> list:
        """Each member's LambdaRepformer.context (a stream computes them once)."""
        return [m.context(before, texts, text_mask, memories) for m in self.members]

    def decide(self, ctx: list, after: dict, image_rows: torch.Tensor | None = None) -> torch.Tensor:
        return self._combine([m.decide(c, after, image_rows) for m, c in zip(self.members, ctx)])


def load_model(path, device="cpu") -> LambdaRepformer | SeedEnsemble:
    """A checkpoint (spom.model.pretrained.resolve's forms) as the model it holds: one
    λ-Repformer, or a seed ensemble of them."""
    config = read_config(resolve(path))
    return (SeedEnsemble if "ensemble" in config else LambdaRepformer).from_pretrained(path, device)
