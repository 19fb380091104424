"""Contrastive λ-Repformer's decoder, as configured in the public code (DESIGN.md §1).

    h_diff  = Transformer_1(src = λ(before), tgt = λ(after))   # cross-attention after → before
              (offline preset: tgt = λ(after) + Linear(λ(after) − λ(before)), explicit_difference)
    h_align = Transformer_2(src = language,  tgt = h_diff)     # cross-attention diff → language
    p       = softmax(head(attention_pool(h_align)))

attention="self" (the paper's attention ablation) replaces each encoder-decoder Transformer by
one stack of self-attention layers over [src; tgt], whose tgt positions are the stage's output.

Every feature source has its own Linear to d_model. Inputs are the dicts of a FeatureTable.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from spom.model.config import ATTENTIONS, VARIANTS, DecoderConfig
from spom.errors import SpomError


def _key(source: str) -> str:
    return source.replace(".", "_").replace(":", "__")  # ModuleDict keys cannot hold dots


class AttentionPool(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.score = nn.Linear(d, 1)

    def forward(self, h: torch.Tensor, pad: torch.Tensor | None = None) -> torch.Tensor:
        s = self.score(h).squeeze(-1)
        if pad is not None:
            s = s.masked_fill(pad, float("-inf"))
        return (torch.softmax(s, dim=1).unsqueeze(-1) * h).sum(1)


class Projection(nn.Module):
    """Linear per source to d_model, concatenated into one token sequence."""

    def __init__(self, shapes: dict[str, tuple[int, int]], d: int, token_embeddings: bool):
        super().__init__()
        self.sources = list(shapes)
        self.proj = nn.ModuleDict({_key(s): nn.Linear(dim, d) for s, (_, dim) in shapes.items()})
        self.embed = nn.ParameterDict(
            {_key(s): nn.Parameter(torch.zeros(t, d)) for s, (t, _) in shapes.items()}
        ) if token_embeddings else None

    def forward(self, feats: dict[str, torch.Tensor]) -> torch.Tensor:
        out = []
        for s in self.sources:
            x = self.proj[_key(s)](feats[s])
            if self.embed is not None:
                x = x + self.embed[_key(s)]
            out.append(x)
        return torch.cat(out, dim=1)


def _transformer(cfg: DecoderConfig) -> nn.Transformer:
    return nn.Transformer(d_model=cfg.d_model, nhead=cfg.n_heads, num_encoder_layers=cfg.enc_layers,
                          num_decoder_layers=cfg.dec_layers, dim_feedforward=cfg.ff,
                          dropout=cfg.dropout, activation="gelu", batch_first=True)


def self_attention_layers(cfg: DecoderConfig) -> int:
    """Layers of a self-attention stage: the count nearest the cross stage's parameter budget,
    never below enc_layers + dec_layers. A decoder layer carries one attention block more than an
    encoder layer, so enc + dec self-attention layers alone would be ~14% smaller at paper size."""
    d, f = cfg.d_model, cfg.ff
    attn, ff, norm = 4 * d * d + 4 * d, 2 * d * f + d + f, 2 * d
    layer = attn + ff + 2 * norm
    cross = cfg.enc_layers * layer + cfg.dec_layers * (2 * attn + ff + 3 * norm) + norm  # + final norms
    return max(cfg.enc_layers + cfg.dec_layers, int(cross / layer + 0.5))


class SelfAttentionStage(nn.Module):
    """Self-attention over the concatenation [src; tgt] (same d, heads, FF, dropout, GELU, post-LN
    as the cross stage); returns the tgt positions. Padding masks are concatenated likewise."""

    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, cfg.ff, cfg.dropout,
                                           activation="gelu", batch_first=True)
        # No nested tensors: they would drop padded positions from the output in eval mode.
        self.stack = nn.TransformerEncoder(layer, self_attention_layers(cfg), norm=nn.LayerNorm(cfg.d_model),
                                           enable_nested_tensor=False)

    def forward(self, src, tgt, src_pad=None, tgt_pad=None) -> torch.Tensor:
        pad = None
        if src_pad is not None or tgt_pad is not None:
            pad = torch.cat([_no_pad(src) if src_pad is None else src_pad,
                             _no_pad(tgt) if tgt_pad is None else tgt_pad], dim=1)
        return self.stack(torch.cat([src, tgt], dim=1), src_key_padding_mask=pad)[:, src.shape[1]:]


def _no_pad(x: torch.Tensor) -> torch.Tensor:
    return torch.zeros(x.shape[:2], dtype=torch.bool, device=x.device)


def _stage(cfg: DecoderConfig) -> nn.Module:
    if cfg.attention not in ATTENTIONS:
        raise SpomError(f"unknown decoder attention {cfg.attention!r} (available: {', '.join(ATTENTIONS)})")
    return _transformer(cfg) if cfg.attention == "cross" else SelfAttentionStage(cfg)


def _attend(stage: nn.Module, src, tgt, src_pad=None, tgt_pad=None) -> torch.Tensor:
    if isinstance(stage, SelfAttentionStage):
        return stage(src, tgt, src_pad, tgt_pad)
    return stage(src=src, tgt=tgt, src_key_padding_mask=src_pad, tgt_key_padding_mask=tgt_pad,
                 memory_key_padding_mask=src_pad)


class LambdaRepformer(nn.Module):
    def __init__(self, cfg: DecoderConfig, image_shapes: dict[str, tuple[int, int]],
                 text_shapes: dict[str, tuple[int, int]]):
        super().__init__()
        if cfg.variant not in VARIANTS:
            raise SpomError(f"unknown decoder variant {cfg.variant!r} (available: {', '.join(VARIANTS)})")
        self.cfg = cfg
        # The feature shapes it was built for (checkpoint meta; source → (tokens, dim)).
        self.image_shapes, self.text_shapes = dict(image_shapes), dict(text_shapes)
        d = cfg.d_model
        self.image = Projection(image_shapes, d, cfg.token_embeddings) if cfg.variant != "instruction_only" else None
        self.text = Projection(text_shapes, d, cfg.token_embeddings)
        self.contrast = _stage(cfg) if cfg.variant == "contrastive" else None
        self.difference = nn.Linear(d, d) if self.contrast is not None and cfg.explicit_difference else None
        self.align = _stage(cfg)
        self.pool = AttentionPool(d)
        self.head = nn.Sequential(nn.Linear(d, cfg.head_hidden), nn.BatchNorm1d(cfg.head_hidden),
                                  nn.ReLU(), nn.Linear(cfg.head_hidden, 2))

    def forward(self, before: dict, after: dict, texts: dict, text_mask: torch.Tensor) -> torch.Tensor:
        """Returns logits B×2 (index 1 = success). text_mask: B×L, True for real tokens."""
        lang, pad = self.text(texts), ~text_mask
        if self.cfg.variant == "contrastive":
            hb, ha = self.image(before), self.image(after)
            if self.difference is not None:
                ha = ha + self.difference(ha - hb)
            h = _attend(self.contrast, hb, ha)
            h_pad = None
        elif self.cfg.variant == "after_only":
            h, h_pad = self.image(after), None
        else:
            h, h_pad = lang, pad
        h = _attend(self.align, lang, h, pad, h_pad)
        return self.head(self.pool(h, h_pad))
