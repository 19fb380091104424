"""A trained model ready for robot code: `spom.load(ckpt).predict(instruction, before, after)`."""

from __future__ import annotations

import numpy as np
import torch

from spom.device import describe
from spom.errors import SpomError
from spom.features.cache import FeatureCache
from spom.model.repformer import LambdaRepformer
from spom.presets import Preset
from spom.representation.assemble import build_features, episode_features
from spom.representation.pool import BackbonePool
from spom.train import predict_logits, probs_from_logits


class Predictor:
    def __init__(self, model: LambdaRepformer, precision: str = "fp32"):
        self.model = model
        self.precision = precision
        self.config = model.config
        self.preset = Preset.from_dict(self.config["preset"])
        self.threshold = float(self.config.get("threshold", 0.5))
        self.temperature = float(self.config.get("temperature", 1.0))
        # Fine-tuned backbones run inside the model (on pixels), with the checkpoint's weights.
        self.pool = BackbonePool(self.preset.representation, model.layout.fine_tuned, model.layout,
                                 model.device, precision)

    @classmethod
    def load(cls, path, device="auto", precision: str = "fp32") -> "Predictor":
        """device: auto (CUDA, else MPS, else CPU), cpu, cuda, cuda:N or mps; precision: fp32,
        bf16 or fp16 (autocast of backbones and decoder)."""
        model = LambdaRepformer.from_pretrained(path, device)
        try:
            pred = cls(model, precision)
        except (KeyError, TypeError) as e:
            raise SpomError(f"{path}: incomplete checkpoint config (field {e})") from None
        except SpomError as e:
            raise SpomError(f"{path}: {e}") from None
        pred._check_backbones(path)
        return pred

    def _check_backbones(self, path) -> None:
        # The same weights *and* preprocessing as in training, or the features mean something else.
        have, want = self.pool.ids(), self.config.get("backbones", {})
        for name, bid in want.items():
            if have.get(name) != bid:
                raise SpomError(f"{path}: checkpoint was trained with backbone {bid!r}; "
                                f"this installation gives {have.get(name)!r}")

    @property
    def device(self) -> str:
        """What ran the model, e.g. "cpu (fp32)", "cuda:0 (NVIDIA H100, bf16)"."""
        return describe(self.model.device, self.precision)

    @property
    def representations(self) -> dict:
        return self.config["representations"]

    def _probs(self, table) -> np.ndarray:
        return probs_from_logits(predict_logits(self.model, table, precision=self.precision), self.temperature)

    def predict_many(self, instructions: list[str], befores: list, afters: list,
                     narratives: list[tuple[str, str]] | None = None,
                     cache: FeatureCache | None = None, progress: bool = False) -> np.ndarray:
        with torch.inference_mode():
            table = build_features(self.pool, instructions, befores, afters, None, narratives, cache, progress)
            return self._probs(table)

    def predict(self, instruction: str, before, after, narrative_before: str | None = None,
                narrative_after: str | None = None) -> float:
        """P(success). before/after: image paths, PIL images or numpy arrays (any size, RGB,
        grayscale or RGBA)."""
        narratives = [(narrative_before, narrative_after)] if self.preset.representation.nr else None
        return float(self.predict_many([instruction], [before], [after], narratives)[0])

    def stream(self, instruction: str, before, confirm: int | None = None, threshold: float | None = None,
               narrative_before: str | None = None):
        """A FrameStream (spom.stream): `p = stream.push(frame)` gives P(success) of each new frame
        as the after image, the before image and the instruction encoded once; `stream.alarm`
        fires at the confirm-th consecutive frame at or above threshold (defaults: the
        checkpoint's `stream_confirm` or 2; this predictor's threshold)."""
        from spom.stream import FrameStream

        return FrameStream(self, instruction, before, confirm, threshold, narrative_before)

    def predict_episodes(self, episodes, cache: FeatureCache | None = None, progress: bool = True) -> np.ndarray:
        with torch.inference_mode():
            return self._probs(episode_features(self.pool, episodes, cache, progress))

    def push_to_hub(self, repo_id: str, private: bool = False, token: str | None = None) -> str:
        return self.model.push_to_hub(repo_id, private, token)
