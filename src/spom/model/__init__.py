"""The trainable model: Contrastive λ-Repformer's decoder (with any fine-tuned backbones inside),
its config beside it, and saving / loading in the Hugging Face convention."""

from spom.model.repformer import DecoderConfig, LambdaRepformer

__all__ = ["DecoderConfig", "LambdaRepformer"]
