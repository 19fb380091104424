"""The trainable model: Contrastive λ-Repformer's decoder (with any fine-tuned backbones inside),
its config beside it, seed ensembles of it, and saving / loading in the Hugging Face convention."""

from spom.model.ensemble import SeedEnsemble, load_model
from spom.model.repformer import DecoderConfig, LambdaRepformer

__all__ = ["DecoderConfig", "LambdaRepformer", "SeedEnsemble", "load_model"]
