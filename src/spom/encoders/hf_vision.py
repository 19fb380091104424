"""Hugging Face image backbones (and the text towers of CLIP / SigLIP) through `from_pretrained`.

    hf-vit:<id|folder>          cls (1×768 for ViT-B), grid (patch tokens)
    hf-dinov2:<id|folder>       cls (1×1024 for DINOv2-L), grid
    hf-clip:<id|folder>         pooled: the projected image embedding (get_image_features)
    hf-clip-text:<id|folder>    pooled: the projected text embedding (get_text_features)
    hf-siglip:<id|folder>, hf-siglip-text:<id|folder>   the same for SigLIP

`vit-b16-in21k` and `dinov2-large` are the paper's models (DESIGN.md §1). A model id is looked up
in the Hugging Face cache (HF_HOME) and downloaded when online; a folder is read as it is. Images
are preprocessed as the model's own image processor does (its preprocessor_config.json), and
the settings are part of the backbone id, so the feature cache never mixes two preprocessings.
"""

from __future__ import annotations

import torch

from spom.encoders.imageprep import CLIP_MEAN, CLIP_STD, HALF, IMAGENET_MEAN, IMAGENET_STD, ImagePrep
from spom.encoders.registry import Backbone, TrainableImageBackbone, register, register_prefix
from spom.errors import SpomError


def quiet_transformers() -> None:
    from transformers.utils import logging as hf_logging

    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()


def from_pretrained(cls, name_or_path: str, what: str, prefix: str, model_type: str, tower: str | None = None):
    """cls.from_pretrained, with a missing model turned into one line saying how to provide it.
    model_type: the checkpoint's config.model_type this family reads (another family's weights
    would load half-random). tower: one tower ("vision_config" / "text_config") of a two-tower
    checkpoint; it gets the checkpoint's projection size (a tower config may not carry it)."""
    from transformers import AutoConfig

    quiet_transformers()
    try:
        cfg = AutoConfig.from_pretrained(name_or_path)
        if cfg.model_type != model_type:
            raise SpomError(f"{name_or_path!r} is a {cfg.model_type!r} model, not a {what} ({model_type!r})")
        if tower is not None:
            full, cfg = cfg, getattr(cfg, tower)
            if hasattr(full, "projection_dim"):
                cfg.projection_dim = full.projection_dim
        return cls.from_pretrained(name_or_path, config=cfg).eval()
    except (OSError, ValueError, RuntimeError) as e:  # missing, not cached, or unreadable
        raise SpomError(
            f"{what} {name_or_path!r} could not be loaded ({str(e).splitlines()[0]}); with no network, "
            f"put it in the Hugging Face cache (HF_HOME) or give a local folder ('{prefix}:/path/to/folder' "
            "in the preset)") from None


def preprocessor_config(name_or_path: str) -> dict | None:
    from transformers import ImageProcessingMixin

    try:
        return ImageProcessingMixin.get_image_processor_dict(name_or_path)[0]
    except OSError:  # none saved with the model: the family's defaults apply
        return None


class _HFImage(TrainableImageBackbone):
    """One family: which model class, the processor defaults, and which outputs it gives."""

    prefix: str
    what: str
    model_type: str
    int_size_is_square: bool
    tower: str | None = None

    def __init__(self, name_or_path: str, label: str | None = None):
        self.net = from_pretrained(self._model_class(), name_or_path, self.what, self.prefix, self.model_type,
                                   self.tower)
        cfg = self.net.config
        self.prep = ImagePrep.from_hf(preprocessor_config(name_or_path), self._default_prep(cfg),
                                      self.int_size_is_square)
        self.id = f"{self.prefix}:{label or name_or_path}@{self.prep.tag()}"
        self.outputs = self._outputs(cfg)

    def forward_batch(self, pixels: torch.Tensor) -> dict[str, torch.Tensor]:
        return self._forward(pixels)


class _CLSAndPatches(_HFImage):
    """ViT / DINOv2: the final-layer-normed CLS token and the patch tokens as a grid."""

    int_size_is_square = True

    def _outputs(self, cfg):
        h, w = self.prep.out_size
        return {"cls": (1, cfg.hidden_size), "grid": ((h // cfg.patch_size) * (w // cfg.patch_size), cfg.hidden_size)}

    def _forward(self, x):
        hidden = self.net(pixel_values=x).last_hidden_state
        return {"cls": hidden[:, :1].contiguous(), "grid": hidden[:, 1:].contiguous()}


class HFViT(_CLSAndPatches):
    prefix, what, model_type = "hf-vit", "ViT model", "vit"

    def _model_class(self):
        from transformers import ViTModel

        return ViTModel

    def _default_prep(self, cfg):  # ViTImageProcessor's defaults
        return ImagePrep(size=(cfg.image_size, cfg.image_size), resample=2, mean=HALF, std=HALF)


class HFDinov2(_CLSAndPatches):
    """Dinov2Model interpolates its position embeddings (trained at 518) to the 224 crop."""

    prefix, what, model_type = "hf-dinov2", "DINOv2 model", "dinov2"
    int_size_is_square = False  # BitImageProcessor: an integer size is the shorter side

    def _model_class(self):
        from transformers import Dinov2Model

        return Dinov2Model

    def _default_prep(self, cfg):  # facebook/dinov2-*'s preprocessor_config.json
        return ImagePrep(shortest_edge=256, crop=(224, 224), resample=3, mean=IMAGENET_MEAN, std=IMAGENET_STD)


class HFCLIPImage(_HFImage):
    prefix, what, model_type, tower = "hf-clip", "CLIP model", "clip", "vision_config"
    int_size_is_square = False

    def _model_class(self):
        from transformers import CLIPVisionModelWithProjection

        return CLIPVisionModelWithProjection  # the image tower of a CLIPModel checkpoint

    def _default_prep(self, cfg):
        s = cfg.image_size
        return ImagePrep(shortest_edge=s, crop=(s, s), resample=3, mean=CLIP_MEAN, std=CLIP_STD)

    def _outputs(self, cfg):
        return {"pooled": (1, cfg.projection_dim)}

    def _forward(self, x):
        return {"pooled": self.net(pixel_values=x).image_embeds[:, None, :]}


class HFSiglipImage(_HFImage):
    prefix, what, model_type, tower = "hf-siglip", "SigLIP model", "siglip", "vision_config"
    int_size_is_square = True

    def _model_class(self):
        from transformers import SiglipVisionModel

        return SiglipVisionModel

    def _default_prep(self, cfg):
        s = cfg.image_size
        return ImagePrep(size=(s, s), resample=3, mean=HALF, std=HALF)

    def _outputs(self, cfg):
        return {"pooled": (1, cfg.hidden_size)}

    def _forward(self, x):  # the attention-pooling head's output, as get_image_features
        return {"pooled": self.net(pixel_values=x).pooler_output[:, None, :]}


class _HFPairedText(Backbone):
    """The text tower of a CLIP / SigLIP checkpoint: one pooled, projected embedding per text."""

    kind = "text"
    prefix: str
    what: str
    model_type: str
    tower: str

    def __init__(self, name_or_path: str, label: str | None = None):
        from transformers import AutoTokenizer

        self.net = from_pretrained(self._model_class(), name_or_path, self.what, self.prefix, self.model_type,
                                   self.tower)
        try:
            self.tokenizer = AutoTokenizer.from_pretrained(name_or_path)
        except (OSError, ValueError) as e:
            raise SpomError(f"tokenizer of {name_or_path!r} could not be loaded ({str(e).splitlines()[0]}); "
                            "the model folder must hold its tokenizer files") from None
        self.max_tokens = self.net.config.max_position_embeddings
        self.id = f"{self.prefix}:{label or name_or_path}@tok{self.max_tokens}"
        self.outputs = {"pooled": (1, self._dim(self.net.config))}


class HFCLIPText(_HFPairedText):
    prefix, what, model_type, tower = "hf-clip-text", "CLIP model", "clip", "text_config"

    def _model_class(self):
        from transformers import CLIPTextModelWithProjection

        return CLIPTextModelWithProjection

    def _dim(self, cfg):
        return cfg.projection_dim

    @torch.no_grad()
    def encode(self, batch: list[str]) -> dict[str, torch.Tensor]:
        enc = self.tokenizer(batch, padding=True, truncation=True, max_length=self.max_tokens, return_tensors="pt")
        out = self.net(input_ids=enc["input_ids"], attention_mask=enc["attention_mask"])
        return {"pooled": out.text_embeds[:, None, :]}


class HFSiglipText(_HFPairedText):
    prefix, what, model_type, tower = "hf-siglip-text", "SigLIP model", "siglip", "text_config"

    def _model_class(self):
        from transformers import SiglipTextModel

        return SiglipTextModel

    def _dim(self, cfg):
        return cfg.projection_size if getattr(cfg, "projection_size", None) else cfg.hidden_size

    @torch.no_grad()
    def encode(self, batch: list[str]) -> dict[str, torch.Tensor]:
        # SigLIP was trained on texts padded to the full length, without an attention mask.
        enc = self.tokenizer(batch, padding="max_length", truncation=True, max_length=self.max_tokens,
                             return_tensors="pt")
        return {"pooled": self.net(input_ids=enc["input_ids"]).pooler_output[:, None, :]}


for _cls in (HFViT, HFDinov2, HFCLIPImage, HFSiglipImage, HFCLIPText, HFSiglipText):
    register_prefix(_cls.prefix)(_cls)
register("vit-b16-in21k")(lambda: HFViT("google/vit-base-patch16-224-in21k"))
register("dinov2-large")(lambda: HFDinov2("facebook/dinov2-large"))
