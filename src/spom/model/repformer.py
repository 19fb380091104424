"""Contrastive λ-Repformer's decoder, as configured in the public code (docs/paper.md).

    h_diff  = Transformer_1(src = λ(before), tgt = λ(after))   # cross-attention after → before
              (offline preset: tgt = Linear(λ(after) − λ(before)), explicit_difference + difference_only;
     without difference_only, tgt = λ(after) + Linear(λ(after) − λ(before)))
    h_align = Transformer_2(src = language,  tgt = h_diff)     # cross-attention diff → language
    p       = softmax(head(attention_pool(h_align)))

attention="self" (the paper's attention ablation) replaces each encoder-decoder Transformer by
one stack of self-attention layers over [src; tgt], whose tgt positions are the stage's output.

variant="single_stream" is the UNITER-style baseline (docs/baselines.md): no stages, one BERT-layout
encoder over [CLS; λ(before); λ(after); instruction], each part with a segment embedding, the
[CLS] position to the head. Its layers can start from a UNITER (or any BERT) checkpoint
(model/bert_weights.py, decoder.init).

Every feature source has its own Linear to d_model; the token layout (representation/layout.py)
says which sources, in which order. Image backbones that are fine-tuned (the paper's unfrozen
table) live inside the model and run on preprocessed pixels in the forward pass, so the loss
trains them too. Saving and loading: model/pretrained.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from spom.errors import require
from spom.model.pretrained import DEFAULT_DESCRIPTION, PretrainedModel
from spom.representation.layout import TokenLayout, pixel_key, slot_tensor

VARIANTS = ("contrastive", "after_only", "instruction_only", "single_stream")
FROM_SCRATCH = "trained from scratch"  # a decoder's weights when none were loaded
DESCRIBED = {  # what each variant is, in words (model cards)
    "contrastive": DEFAULT_DESCRIPTION,
    "after_only": "a sanity model reading the instruction and the after image only",
    "instruction_only": "a sanity model reading the instruction only",
    "single_stream": "the UNITER-style single-stream baseline (Chen et al., ECCV 2020)",
}
ATTENTIONS = ("cross", "self")
# What a saved decoder config without the field meant (DecoderConfig.from_saved).
SAVED_WITHOUT = {"difference_only": False}


@dataclass
class DecoderConfig:
    """The defaults are the offline preset's (presets/offline.toml); presets/paper.toml holds the
    public code's (d 512, 8 heads, 4+4 layers, FF 2048, dropout 0.4)."""

    # contrastive: the λ-Repformer (before→after, then language→difference).
    # after_only / instruction_only: sanity models that see less (same code, stages skipped).
    # single_stream: the UNITER-style baseline, one encoder of enc_layers layers (dec_layers unused).
    variant: str = "contrastive"
    d_model: int = 128
    n_heads: int = 4
    enc_layers: int = 1
    dec_layers: int = 1
    ff: int = 256
    dropout: float = 0.2
    head_hidden: int = 128
    # A learned embedding per source token (type + grid position). The public code has none;
    # without it the pooled grid is an unordered set of patches.
    token_embeddings: bool = True
    # Stage 1's target is λ(after) + Linear(λ(after) − λ(before)) instead of λ(after) alone: an
    # explicit per-token change signal (grid tokens are aligned, the camera is fixed). The public
    # code has none; on 840 training episodes the cross-attention alone does not find it reliably.
    explicit_difference: bool = True
    # With explicit_difference: the target is Linear(λ(after) − λ(before)) alone, what changed
    # without the after image's own look (the part a new camera or robot changes most). Without
    # explicit_difference the target is λ(after), whatever this says.
    difference_only: bool = True
    # "cross": each stage an encoder-decoder Transformer (the public code). "self": the paper's
    # attention ablation, self-attention over [src; tgt] at the same parameter budget.
    attention: str = "cross"
    # single_stream only: BERT-layout encoder weights to start from (a UNITER .pt, a BERT
    # model.safetensors or its folder). Empty: trained from scratch on the frozen features.
    init: str = ""

    @classmethod
    def from_saved(cls, values: dict) -> "DecoderConfig":
        """A checkpoint's decoder: a field added since it was written takes the value that
        reproduces the model it saved, not today's default."""
        return cls(**{**SAVED_WITHOUT, **values})

    def __post_init__(self):
        require(self.variant in VARIANTS, "decoder.variant", f"must be one of {', '.join(VARIANTS)}", self.variant)
        require(self.attention in ATTENTIONS, "decoder.attention", f"must be one of {', '.join(ATTENTIONS)}",
                self.attention)
        for name in ("d_model", "n_heads", "enc_layers", "dec_layers", "ff", "head_hidden"):
            v = getattr(self, name)
            require(isinstance(v, int) and not isinstance(v, bool) and v >= 1, f"decoder.{name}",
                    "must be an integer of at least 1", v)
        require(self.d_model % self.n_heads == 0, "decoder.n_heads", f"must divide d_model ({self.d_model})",
                self.n_heads)
        require(isinstance(self.init, str), "decoder.init", "must be a path (a string)", self.init)
        require(not self.init or self.variant == "single_stream", "decoder.init",
                f"is for the single_stream variant only (this decoder's is {self.variant!r})", self.init)
        require(isinstance(self.dropout, (int, float)) and 0.0 <= self.dropout < 1.0, "decoder.dropout",
                "must be a number in [0, 1)", self.dropout)


def _key(name: str) -> str:
    return name.replace(".", "_").replace(":", "__")  # ModuleDict keys cannot hold dots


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


class SingleStream(nn.Module):
    """UNITER's single stream over already projected tokens: segment embeddings (before, after,
    instruction), a learned [CLS], LayerNorm and dropout as BERT's embeddings end, then
    enc_layers BERT layers (post-LN, GELU, LayerNorm eps 1e-12, no final norm: the layout
    model/bert_weights.py loads UNITER's weights into). Returns the [CLS] position."""

    SEGMENTS = 3

    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        d = cfg.d_model
        self.cls = nn.Parameter(torch.zeros(1, 1, d))
        self.segment = nn.Embedding(self.SEGMENTS, d)
        nn.init.normal_(self.segment.weight, std=0.02)  # BERT's initialisation: small beside the tokens
        self.norm = nn.LayerNorm(d, eps=1e-12)
        self.dropout = nn.Dropout(cfg.dropout)
        layer = nn.TransformerEncoderLayer(d, cfg.n_heads, cfg.ff, cfg.dropout, activation="gelu",
                                           layer_norm_eps=1e-12, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.enc_layers, enable_nested_tensor=False)

    def forward(self, parts: list[torch.Tensor], pads: list[torch.Tensor | None]) -> torch.Tensor:
        """parts: B×T_i×d in segment order; pads: their padding masks (None: no padding)."""
        cls = self.cls.expand(len(parts[0]), -1, -1)
        x = torch.cat([cls] + [p + self.segment.weight[i] for i, p in enumerate(parts)], dim=1)
        pad = torch.cat([_no_pad(cls)] + [_no_pad(p) if m is None else m for p, m in zip(parts, pads)], dim=1)
        return self.encoder(self.dropout(self.norm(x)), src_key_padding_mask=pad)[:, 0]


def _no_pad(x: torch.Tensor) -> torch.Tensor:
    return torch.zeros(x.shape[:2], dtype=torch.bool, device=x.device)


def _stage(cfg: DecoderConfig) -> nn.Module:
    return _transformer(cfg) if cfg.attention == "cross" else SelfAttentionStage(cfg)


def _attend(stage: nn.Module, src, tgt, src_pad=None, tgt_pad=None, memory=None) -> torch.Tensor:
    """One stage: tgt attends to src. A cross stage's encoder memory of src may be given (it
    does not depend on tgt, so a stream computes it once)."""
    if isinstance(stage, SelfAttentionStage):
        return stage(src, tgt, src_pad, tgt_pad)
    if memory is None:
        memory = stage.encoder(src, src_key_padding_mask=src_pad)
    return stage.decoder(tgt, memory, tgt_key_padding_mask=tgt_pad, memory_key_padding_mask=src_pad)


class LambdaRepformer(PretrainedModel):
    config_class = DecoderConfig
    decoder_weights = FROM_SCRATCH  # or what model/bert_weights.py loaded (train.make_model)

    def __init__(self, cfg: DecoderConfig, layout: TokenLayout, backbones: dict | None = None):
        """backbones: name → TrainableImageBackbone for each of layout.fine_tuned."""
        super().__init__()
        self.cfg, self.layout = cfg, layout
        d = cfg.d_model
        image, text = layout.image_shapes(), layout.text_shapes()
        self.image = Projection(image, d, cfg.token_embeddings) if cfg.variant != "instruction_only" else None
        self.text = Projection(text, d, cfg.token_embeddings)
        self.contrast = _stage(cfg) if cfg.variant == "contrastive" else None
        self.difference = nn.Linear(d, d) if self.contrast is not None and cfg.explicit_difference else None
        single = cfg.variant == "single_stream"
        self.single = SingleStream(cfg) if single else None
        self.align = _stage(cfg) if not single else None
        self.pool = AttentionPool(d) if not single else None
        self.head = nn.Sequential(nn.Linear(d, cfg.head_hidden), nn.BatchNorm1d(cfg.head_hidden),
                                  nn.ReLU(), nn.Linear(cfg.head_hidden, 2))
        backbones = backbones or {}
        missing = [n for n in layout.fine_tuned if n not in backbones]
        if missing:
            raise ValueError(f"fine-tuned backbone(s) {missing} not given")
        self.backbones = {n: backbones[n] for n in layout.fine_tuned}
        self.nets = nn.ModuleDict({_key(n): bb.net for n, bb in self.backbones.items()})

    @property
    def description(self) -> str:
        return DESCRIBED[self.cfg.variant]

    @property
    def device(self) -> torch.device:
        return self.head[0].weight.device

    def to(self, *args, **kwargs) -> "LambdaRepformer":
        super().to(*args, **kwargs)
        for bb in self.backbones.values():  # their nets moved with the module; inputs follow
            bb.device = self.device
        return self

    def train(self, mode: bool = True) -> "LambdaRepformer":
        # Fine-tuned backbones keep their pretrained BatchNorm statistics: batches of 32 (or
        # fewer) are too small to re-estimate them, so they always run in eval mode.
        super().train(mode)
        self.nets.eval()
        return self

    def param_groups(self, lr: float, weight_decay: float, backbone_lr: float) -> list[dict]:
        """The decoder at lr; fine-tuned backbones at backbone_lr and without weight decay (it
        would pull pretrained weights towards zero)."""
        decoder = [p for n, p in self.named_parameters() if not n.startswith("nets.")]
        groups = [{"params": decoder, "lr": lr, "weight_decay": weight_decay}]
        if len(self.nets):
            groups.append({"params": list(self.nets.parameters()), "lr": backbone_lr, "weight_decay": 0.0})
        return groups

    def _tuned_slots(self, before: dict, after: dict) -> tuple[dict, dict]:
        """The fine-tuned backbones' slots, computed from their pixels (before and after in one pass)."""
        before, after = dict(before), dict(after)
        for name, bb in self.backbones.items():
            key = pixel_key(name)
            n = len(before[key])
            out = bb.forward_batch(torch.cat([before.pop(key), after.pop(key)]).float())
            for slot in self.layout.tuned_slots(name):
                t = slot_tensor(out, slot.output, self.layout.grid_pool)
                before[slot.key], after[slot.key] = t[:n], t[n:]
        return before, after

    def forward(self, before: dict, after: dict, texts: dict, text_mask: torch.Tensor,
                image_rows: torch.Tensor | None = None) -> torch.Tensor:
        """Returns logits B×2 (index 1 = success). before/after: slot key → N×T×D (and pixels of
        fine-tuned backbones); texts: language source → B×L×D; text_mask: B×L, True = real token.
        image_rows: the image row (of N) each of the B instructions is asked of; None: row i for
        instruction i (N = B). An image pair asked twice (training's grounding hinge) then goes
        through the image side (projections, stage 1: neither sees the instruction) once."""
        if self.backbones:
            before, after = self._tuned_slots(before, after)
        return self.decide(self.context(before, texts, text_mask), after, image_rows)

    def context(self, before: dict, texts: dict, text_mask: torch.Tensor, memories: bool = False) -> dict:
        """What does not depend on the after image: the projected instruction and λ(before); with
        memories, also each cross stage's encoder memory of them (stage 1's of λ(before), stage
        2's of the instruction). A stream computes it once and decides each frame from it
        (stream.py). Training leaves the memories to decide, so every operation, dropout draw and
        gradient sum happens in the order of the published forward (same numbers to the bit)."""
        ctx = {"lang": self.text(texts), "pad": ~text_mask}
        if self.cfg.variant in ("contrastive", "single_stream"):
            ctx["hb"] = self.image(before)
        if memories and self.single is None:
            if "hb" in ctx and not isinstance(self.contrast, SelfAttentionStage):
                ctx["memory_before"] = self.contrast.encoder(ctx["hb"])
            if not isinstance(self.align, SelfAttentionStage):
                ctx["memory_language"] = self.align.encoder(ctx["lang"], src_key_padding_mask=ctx["pad"])
        return ctx

    def decide(self, ctx: dict, after: dict, image_rows: torch.Tensor | None = None) -> torch.Tensor:
        """Logits for the after image's slots, given context(before, instruction) (image_rows: forward's)."""
        lang, pad = ctx["lang"], ctx["pad"]

        def per_instruction(h):  # image-side rows → one per instruction
            return h if image_rows is None else h[image_rows]

        if self.single is not None:
            return self.head(self.single([per_instruction(ctx["hb"]), per_instruction(self.image(after)), lang],
                                         [None, None, pad]))
        if self.cfg.variant == "contrastive":
            hb, ha = ctx["hb"], self.image(after)
            if self.difference is not None:
                change = self.difference(ha - hb)
                ha = change if self.cfg.difference_only else ha + change
            h = per_instruction(_attend(self.contrast, hb, ha, memory=ctx.get("memory_before")))
            h_pad = None
        elif self.cfg.variant == "after_only":
            h, h_pad = per_instruction(self.image(after)), None
        else:
            h, h_pad = lang, pad
        h = _attend(self.align, lang, h, pad, h_pad, memory=ctx.get("memory_language"))
        return self.head(self.pool(h, h_pad))
