"""Config dataclasses for the decoder and its training, and the named presets.

Every checkpoint stores these, so a checkpoint alone rebuilds the model.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

from spom.encoders.representation import RepresentationConfig
from spom.errors import SpomError

VARIANTS = ("contrastive", "after_only", "instruction_only")
ATTENTIONS = ("cross", "self")


@dataclass
class DecoderConfig:
    # contrastive: the λ-Repformer (before→after, then language→difference).
    # after_only / instruction_only: sanity models that see less (same code, stages skipped).
    variant: str = "contrastive"
    d_model: int = 512
    n_heads: int = 8
    enc_layers: int = 4
    dec_layers: int = 4
    ff: int = 2048
    dropout: float = 0.4
    head_hidden: int = 128
    # A learned embedding per source token (type + grid position). The public code has none;
    # without it the pooled grid is an unordered set of patches.
    token_embeddings: bool = False
    # Stage 1's target is λ(after) + Linear(λ(after) − λ(before)) instead of λ(after) alone: an
    # explicit per-token change signal (grid tokens are aligned, the camera is fixed). The public
    # code has none; on 840 training episodes the cross-attention alone does not find it reliably.
    explicit_difference: bool = False
    # "cross": each stage an encoder-decoder Transformer (the public code). "self": the paper's
    # attention ablation, self-attention over [src; tgt] at the same parameter budget (repformer.py).
    attention: str = "cross"


@dataclass
class TrainConfig:
    epochs: int = 150
    batch_size: int = 32
    optimizer: str = "adam"  # "adam": coupled L2 as in the public code; "adamw": decoupled
    lr: float = 1e-6
    weight_decay: float = 0.1
    # Fraction of each batch's successes re-paired with another task's instruction (nearest in
    # language space, so antonyms first) and labelled failure, as SP-RT-1 built its negatives.
    swap_augment: float = 0.0
    seed: int = 0
    # Image backbones fine-tuned end to end with the decoder (the paper's unfrozen table; no
    # feature cache for them, finetune.py), at their own small learning rate.
    unfreeze: list[str] = field(default_factory=list)
    backbone_lr: float = 1e-5


@dataclass
class Preset:
    name: str
    representation: RepresentationConfig = field(default_factory=RepresentationConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "Preset":
        def make(cls, values):
            names = {f.name for f in fields(cls)}
            unknown = set(values) - names
            if unknown:
                raise SpomError(f"config field(s) {sorted(unknown)} unknown to {cls.__name__}")
            return cls(**values)

        return Preset(d["name"], make(RepresentationConfig, d["representation"]),
                      make(DecoderConfig, d["decoder"]), make(TrainConfig, d["train"]))


def paper_preset() -> Preset:
    """The public code's decoder and optimiser (DESIGN.md §1), on the offline backbones until
    the paper's own backbones are available: 196 grid tokens, d 512, 4+4 layers, 150 epochs."""
    rep = RepresentationConfig(grid_pool=1)
    return Preset("paper", rep, DecoderConfig(), TrainConfig())


def offline_preset() -> Preset:
    """Sized so the demo trains in minutes on 2 CPU cores: 7×7 grid (50 tokens an image),
    d 128, one encoder and one decoder layer per stage, AdamW at 3e-4 for 30 epochs."""
    return Preset(
        "offline",
        RepresentationConfig(grid_pool=2),
        DecoderConfig(d_model=128, n_heads=4, enc_layers=1, dec_layers=1, ff=256, dropout=0.1,
                      token_embeddings=True, explicit_difference=True),
        TrainConfig(epochs=30, batch_size=32, optimizer="adamw", lr=3e-4, weight_decay=0.01,
                    swap_augment=0.25),
    )


PRESETS = {"offline": offline_preset, "paper": paper_preset}


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise SpomError(f"unknown preset {name!r} (available: {', '.join(PRESETS)})")
    return PRESETS[name]()
