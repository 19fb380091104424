"""Hugging Face image backbones (and the text towers of CLIP / SigLIP) through `from_pretrained`.

    hf-vit:<id|folder>          cls (1×768 for ViT-B), grid (patch tokens)
    hf-dinov2:<id|folder>       cls (1×1024 for DINOv2-L), grid
    hf-clip:<id|folder>         pooled: the projected image embedding (get_image_features)
    hf-clip-text:<id|folder>    pooled: the projected text embedding (get_text_features)
    hf-siglip:<id|folder>, hf-siglip-text:<id|folder>   the same for SigLIP

`vit-b16-in21k` and `dinov2-large` are the paper's models (docs/paper.md). A model id is looked
up in the Hugging Face cache (HF_HOME) and downloaded when online; a folder is read as it is.
Images are preprocessed by the model's own transformers image processor (its
preprocessor_config.json; the family's defaults when it has none), with the PIL backend, which
needs no torchvision. The processor's settings are part of the backbone id, so the feature cache
never mixes two preprocessings.
"""

from __future__ import annotations

import hashlib
import json
from abc import abstractmethod

import torch

from spom.backbones.hf import loading, transformers_major
from spom.backbones.registry import Backbone, TrainableImageBackbone, register, register_prefix
from spom.errors import SpomError

IMAGENET_MEAN, IMAGENET_STD = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]
HALF = [0.5, 0.5, 0.5]
CLIP_MEAN, CLIP_STD = [0.48145466, 0.4578275, 0.40821073], [0.26862954, 0.26130258, 0.27577711]
BILINEAR, BICUBIC = 2, 3  # PIL's codes
_RESAMPLE_NAMES = {0: "nearest", 1: "lanczos", 2: "bilinear", 3: "bicubic", 4: "box", 5: "hamming"}
# to_dict() entries that name the class or where it came from, not what it does to an image.
_NOT_SETTINGS = {"image_processor_type", "processor_class", "feature_extractor_type", "auto_map", "backend"}


def _where(prefix: str) -> str:
    return f"a local folder ('{prefix}:/path/to/folder' in the preset)"


def load_model(cls, name_or_path: str, what: str, prefix: str, model_type: str, tower: str | None = None):
    """cls.from_pretrained, with a missing model turned into one line saying how to provide it.
    model_type: the checkpoint's config.model_type this family reads (another family's weights
    would load half-random). tower: one tower ("vision_config" / "text_config") of a two-tower
    checkpoint; it gets the checkpoint's projection size (a tower config may not carry it)."""
    from transformers import AutoConfig

    with loading(what, name_or_path, _where(prefix)):
        cfg = AutoConfig.from_pretrained(name_or_path)
        if cfg.model_type != model_type:
            raise SpomError(f"{name_or_path!r} is a {cfg.model_type!r} model, not a {what} ({model_type!r})")
        if tower is not None:
            full, cfg = cfg, getattr(cfg, tower)
            if hasattr(full, "projection_dim"):
                cfg.projection_dim = full.projection_dim
        return cls.from_pretrained(name_or_path, config=cfg).eval()


def image_processor(name_or_path: str, family_class: str, defaults: dict):
    """The model's own image processor on the PIL backend; without a preprocessor_config.json,
    the family's processor class (family_class, e.g. "ViTImageProcessor") built with defaults."""
    import transformers

    v5 = transformers_major() >= 5  # 5.x names the backend; 4.x calls the PIL one "slow"
    try:
        return transformers.AutoImageProcessor.from_pretrained(
            name_or_path, **({"backend": "pil"} if v5 else {"use_fast": False}))
    except OSError:  # none saved with the model
        return getattr(transformers, family_class + ("Pil" if v5 else ""))(**defaults)


def processor_settings(processor) -> dict:
    """What the processor does to an image. Unset options (None) are left out, so an option that
    a later transformers adds, unset, does not change the backbone id."""
    return {k: v for k, v in processor.to_dict().items()
            if k not in _NOT_SETTINGS and not k.startswith("_") and v is not None}


def output_size(settings: dict) -> tuple[int, int] | None:
    """(height, width) of the processed images; None when the processor keeps the input size."""
    crop, size = settings.get("crop_size"), settings.get("size")
    if settings.get("do_center_crop") and crop:
        return (crop, crop) if isinstance(crop, int) else (crop["height"], crop["width"])
    if not settings.get("do_resize", True) or not size:
        return None
    if isinstance(size, int):
        return size, size
    if "shortest_edge" in size:
        return size["shortest_edge"], size["shortest_edge"]
    return size["height"], size["width"]


def processor_tag(settings: dict) -> str:
    """Short, readable + exact name of a processor's settings, e.g. '224x224-bicubic-<digest>'."""
    out = output_size(settings)
    resample = settings.get("resample")
    digest = hashlib.sha1(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:8]
    size = f"{out[0]}x{out[1]}" if out else "native"
    return f"{size}-{_RESAMPLE_NAMES.get(resample, resample)}-{digest}"


class _HFImage(TrainableImageBackbone):
    """One family: its model class, its image processor class and defaults, its outputs."""

    prefix: str
    what: str
    model_type: str
    model_class: str  # in transformers, e.g. "ViTModel"
    processor_class: str  # the family's image processor in transformers, e.g. "ViTImageProcessor"
    tower: str | None = None

    def __init__(self, name_or_path: str, label: str | None = None):
        self.net = load_model(_transformers_class(self.model_class), name_or_path, self.what, self.prefix,
                              self.model_type, self.tower)
        cfg = self.net.config
        with loading(self.what, name_or_path, _where(self.prefix)):
            self.processor = image_processor(name_or_path, self.processor_class, self._default_processor(cfg))
        settings = processor_settings(self.processor)
        self.out_size = output_size(settings) or (cfg.image_size, cfg.image_size)
        self.id = f"{self.prefix}:{label or name_or_path}@{processor_tag(settings)}"
        self.outputs = self._outputs(cfg)

    @abstractmethod
    def _default_processor(self, cfg) -> dict:
        """The processor settings for a model saved without a preprocessor_config.json."""

    @abstractmethod
    def _outputs(self, cfg) -> dict[str, tuple[int, int]]:
        """The outputs (the backbone's `outputs`) for the model's config."""

    def preprocess(self, batch: list) -> torch.Tensor:
        pixels = self.processor(batch, input_data_format="channels_last", return_tensors="pt")["pixel_values"]
        return pixels.to(torch.float32)


def _transformers_class(name: str):
    import transformers

    return getattr(transformers, name)


class _CLSAndPatches(_HFImage):
    """ViT / DINOv2: the final-layer-normed CLS token and the patch tokens as a grid."""

    def _outputs(self, cfg):
        h, w = self.out_size
        return {"cls": (1, cfg.hidden_size), "grid": ((h // cfg.patch_size) * (w // cfg.patch_size), cfg.hidden_size)}

    def forward_batch(self, pixels):
        hidden = self.net(pixel_values=pixels).last_hidden_state
        return {"cls": hidden[:, :1].contiguous(), "grid": hidden[:, 1:].contiguous()}


class HFViT(_CLSAndPatches):
    prefix, what, model_type = "hf-vit", "ViT model", "vit"
    model_class, processor_class = "ViTModel", "ViTImageProcessor"

    def _default_processor(self, cfg):  # ViTImageProcessor's defaults at the model's size
        s = cfg.image_size
        return dict(size={"height": s, "width": s}, resample=BILINEAR, image_mean=HALF, image_std=HALF)


class HFDinov2(_CLSAndPatches):
    """Dinov2Model interpolates its position embeddings (trained at 518) to the 224 crop."""

    prefix, what, model_type = "hf-dinov2", "DINOv2 model", "dinov2"
    model_class, processor_class = "Dinov2Model", "BitImageProcessor"

    def _default_processor(self, cfg):  # facebook/dinov2-*'s preprocessor_config.json
        return dict(size={"shortest_edge": 256}, crop_size={"height": 224, "width": 224}, do_center_crop=True,
                    resample=BICUBIC, image_mean=IMAGENET_MEAN, image_std=IMAGENET_STD)


class HFCLIPImage(_HFImage):
    prefix, what, model_type, tower = "hf-clip", "CLIP model", "clip", "vision_config"
    # The image tower of a CLIPModel checkpoint.
    model_class, processor_class = "CLIPVisionModelWithProjection", "CLIPImageProcessor"

    def _default_processor(self, cfg):
        s = cfg.image_size
        return dict(size={"shortest_edge": s}, crop_size={"height": s, "width": s}, do_center_crop=True,
                    resample=BICUBIC, image_mean=CLIP_MEAN, image_std=CLIP_STD)

    def _outputs(self, cfg):
        return {"pooled": (1, cfg.projection_dim)}

    def forward_batch(self, pixels):
        return {"pooled": self.net(pixel_values=pixels).image_embeds[:, None, :]}


class HFSiglipImage(_HFImage):
    prefix, what, model_type, tower = "hf-siglip", "SigLIP model", "siglip", "vision_config"
    model_class, processor_class = "SiglipVisionModel", "SiglipImageProcessor"

    def _default_processor(self, cfg):
        s = cfg.image_size
        return dict(size={"height": s, "width": s}, resample=BICUBIC, image_mean=HALF, image_std=HALF)

    def _outputs(self, cfg):
        return {"pooled": (1, cfg.hidden_size)}

    def forward_batch(self, pixels):  # the attention-pooling head's output, as get_image_features
        return {"pooled": self.net(pixel_values=pixels).pooler_output[:, None, :]}


class _HFPairedText(Backbone):
    """The text tower of a CLIP / SigLIP checkpoint: one pooled, projected embedding per text."""

    kind = "text"
    prefix: str
    what: str
    model_type: str
    model_class: str
    tower: str

    def __init__(self, name_or_path: str, label: str | None = None):
        from transformers import AutoTokenizer

        self.net = load_model(_transformers_class(self.model_class), name_or_path, self.what, self.prefix,
                              self.model_type, self.tower)
        try:
            self.tokenizer = AutoTokenizer.from_pretrained(name_or_path)
        except (OSError, ValueError) as e:
            raise SpomError(f"tokenizer of {name_or_path!r} could not be loaded ({str(e).splitlines()[0]}); "
                            "the model folder must hold its tokenizer files") from None
        self.max_tokens = self.net.config.max_position_embeddings
        self.id = f"{self.prefix}:{label or name_or_path}@tok{self.max_tokens}"
        self.outputs = {"pooled": (1, self._dim(self.net.config))}

    @abstractmethod
    def _dim(self, cfg) -> int:
        """The embedding size."""


class HFCLIPText(_HFPairedText):
    prefix, what, model_type, tower = "hf-clip-text", "CLIP model", "clip", "text_config"
    model_class = "CLIPTextModelWithProjection"

    def _dim(self, cfg):
        return cfg.projection_dim

    @torch.no_grad()
    def encode(self, batch: list[str]) -> dict[str, torch.Tensor]:
        enc = self.tokenizer(batch, padding=True, truncation=True, max_length=self.max_tokens,
                             return_tensors="pt").to(self.device)
        out = self.net(input_ids=enc["input_ids"], attention_mask=enc["attention_mask"])
        return {"pooled": out.text_embeds[:, None, :]}


class HFSiglipText(_HFPairedText):
    prefix, what, model_type, tower = "hf-siglip-text", "SigLIP model", "siglip", "text_config"
    model_class = "SiglipTextModel"

    def _dim(self, cfg):
        return cfg.projection_size if getattr(cfg, "projection_size", None) else cfg.hidden_size

    @torch.no_grad()
    def encode(self, batch: list[str]) -> dict[str, torch.Tensor]:
        # SigLIP was trained on texts padded to the full length, without an attention mask.
        enc = self.tokenizer(batch, padding="max_length", truncation=True, max_length=self.max_tokens,
                             return_tensors="pt").to(self.device)
        return {"pooled": self.net(input_ids=enc["input_ids"]).pooler_output[:, None, :]}


for _cls in (HFViT, HFDinov2, HFCLIPImage, HFSiglipImage, HFCLIPText, HFSiglipText):
    register_prefix(_cls.prefix)(_cls)
register("vit-b16-in21k")(lambda: HFViT("google/vit-base-patch16-224-in21k"))
register("dinov2-large")(lambda: HFDinov2("facebook/dinov2-large"))
