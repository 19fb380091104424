"""A trained model ready for robot code: `spom.load(ckpt).predict(instruction, before, after)`."""

from __future__ import annotations

import numpy as np
import torch

from spom.backbones.registry import named_by_checkpoint
from spom.device import describe
from spom.errors import SpomError
from spom.features.cache import FeatureCache
from spom.features.store import choose_store
from spom.model.ensemble import SeedEnsemble, load_model
from spom.model.repformer import LambdaRepformer
from spom.operating import DEFAULT, OperatingPoint, choose
from spom.presets import Preset
from spom.representation.assemble import build_features, episode_features, estimated_bytes
from spom.representation.pool import BackbonePool
from spom.train import predict_logits, probs_from_logits


class Predictor:
    def __init__(self, model: LambdaRepformer | SeedEnsemble, precision: str = "fp32", operating_point: str = DEFAULT):
        self.model = model
        self.precision = precision
        self.config = model.config
        self.preset = Preset.from_dict(self.config["preset"])
        self.temperature = float(self.config.get("temperature", 1.0))
        self.use(operating_point)
        # Fine-tuned backbones run inside the model (on pixels), with the checkpoint's weights.
        self.pool = BackbonePool(self.preset.representation, model.layout.fine_tuned, model.layout,
                                 model.device, precision)
        with named_by_checkpoint(model.checkpoint):  # every backbone made now, as the checkpoint names it
            self.backbone_ids = self.pool.ids()

    @classmethod
    def load(cls, path, device="auto", precision: str = "fp32", operating_point: str = DEFAULT) -> "Predictor":
        """device: auto (CUDA, else MPS, else CPU), cpu, cuda, cuda:N or mps; precision: fp32,
        bf16 or fp16 (autocast of backbones and decoder); operating_point: how P(success) becomes
        a decision (spom.operating: default, accuracy, precision:X, recall:X, conformal:A,
        threshold:T), chosen on the checkpoint's validation scores."""
        model = load_model(path, device)  # one λ-Repformer, or a seed ensemble of them
        try:
            pred = cls(model, precision, operating_point)
        except (KeyError, TypeError) as e:
            raise SpomError(f"{path}: incomplete checkpoint config (field {e})") from None
        except SpomError as e:
            raise SpomError(f"{path}: {e}") from None
        pred._check_backbones(path)
        return pred

    def _check_backbones(self, path) -> None:
        # The same weights *and* preprocessing as in training, or the features mean something else.
        have, want = self.backbone_ids, self.config.get("backbones", {})
        if not isinstance(want, dict):
            raise SpomError(f"{path}: field 'backbones' of config.json must be an object of backbone ids "
                            f"(got {type(want).__name__})")
        for name, bid in want.items():
            if have.get(name) != bid:
                raise SpomError(f"{path}: checkpoint was trained with backbone {bid!r}; "
                                f"this installation gives {have.get(name)!r}")

    def use(self, operating_point: str) -> "Predictor":
        """Decide at another operating point from now on (see `load`)."""
        v = self.config.get("validation") or {}
        self.operating_point: OperatingPoint = choose(operating_point, v.get("label"), v.get("p_success"))
        return self

    @property
    def threshold(self) -> float:
        """P(success) at or above which the answer is success (the operating point's)."""
        return self.operating_point.threshold

    def decision(self, p: float) -> dict:
        """P(success) as an answer: {p_success, success, decision (success|failure|unsure),
        threshold, operating_point}."""
        d = self.operating_point.decide(p)
        return {"p_success": float(p), "success": d == "success", "decision": d,
                "threshold": self.threshold, "operating_point": self.operating_point.name}

    def decide(self, instruction: str, before, after, narrative_before: str | None = None,
               narrative_after: str | None = None) -> dict:
        """`predict`'s P(success) with the decision at this predictor's operating point."""
        return self.decision(self.predict(instruction, before, after, narrative_before, narrative_after))

    @property
    def device(self) -> str:
        """What ran the model, e.g. "cpu (fp32)", "cuda:0 (NVIDIA H100, bf16)"."""
        return describe(self.model.device, self.precision)

    @property
    def representations(self) -> dict:
        return self.config["representations"]

    def probs(self, table) -> np.ndarray:
        """P(success) of every sample of a FeatureTable (episode_table's)."""
        return probs_from_logits(predict_logits(self.model, table, precision=self.precision), self.temperature)

    def predict_many(self, instructions: list[str], befores: list, afters: list,
                     narratives: list[tuple[str, str]] | None = None,
                     cache: FeatureCache | None = None, progress: bool = False) -> np.ndarray:
        with torch.inference_mode():
            table = build_features(self.pool, instructions, befores, afters, None, narratives, cache, progress)
            return self.probs(table)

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

    def episode_table(self, episodes, cache: FeatureCache | None = None, progress: bool = True,
                      features_in: str = "memory"):
        """The episodes' FeatureTable; features_in "disk" / "auto" keeps the features in the
        feature store under the cache (bounded memory for a large split: spom.features.store)."""
        store = None
        if cache is not None:
            store = choose_store(features_in, estimated_bytes(self.pool, len(episodes)), cache.root / "tables")
        with torch.inference_mode():
            return episode_features(self.pool, episodes, cache, progress, store)

    def predict_episodes(self, episodes, cache: FeatureCache | None = None, progress: bool = True,
                         features_in: str = "memory") -> np.ndarray:
        """P(success) of each episode (features_in: see episode_table)."""
        return self.probs(self.episode_table(episodes, cache, progress, features_in))

    def instruction_sensitivity(self, table, episodes) -> dict:
        """spom.evaluate.instruction_sensitivity of these episodes (table: episode_table's)."""
        from spom.evaluate import instruction_sensitivity

        return instruction_sensitivity(self.model, table, [e.task for e in episodes], self.temperature,
                                       self.threshold, self.precision)

    def push_to_hub(self, repo_id: str, private: bool = False, token: str | None = None) -> str:
        return self.model.push_to_hub(repo_id, private, token)
