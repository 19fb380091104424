"""The Xiao et al. style baseline (docs/baselines.md, "Xiao et al. style"): a classifier on frozen
pooled embeddings of the first and last image and of the instruction. The input is the
concatenation [before, after, after − before, instruction] of the pooled sources ("...:pooled" /
"...:cls") of a FeatureTable (spom.representation.assemble), standardised on the training split;
the head is an MLP with one hidden layer and dropout, trained with AdamW on class-weighted cross
entropy, stopped early on validation accuracy, then temperature-calibrated on validation like the
main model (spom.train.fit_temperature)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from spom.errors import SpomError
from spom.representation.config import split_source

POOLED_OUTPUTS = ("pooled", "cls", "pooler")


@dataclass(frozen=True)
class XiaoConfig:
    hidden: int = 256
    dropout: float = 0.3
    lr: float = 1e-3
    weight_decay: float = 1e-2
    epochs: int = 300
    batch_size: int = 64
    patience: int = 30  # epochs without a better validation accuracy before stopping


def pooled_sources(image_sources: list[str], language: list[str]) -> tuple[list[str], str]:
    """The pooled image sources and the first pooled language source of a representation; a
    one-line SpomError when it has none (the baseline needs one vector per image and per text)."""
    images = [s for s in image_sources if split_source(s)[1] in POOLED_OUTPUTS]
    texts = [s for s in language if split_source(s)[1] in POOLED_OUTPUTS]
    if not images or not texts:
        raise SpomError("the Xiao et al. baseline needs a pooled image source and a pooled language source "
                        f"(outputs {', '.join(POOLED_OUTPUTS)}); this preset has SR/AR {image_sources} and "
                        f"language {language}")
    return images, texts[0]


def inputs(table, images: list[str], text: str, instr: torch.Tensor | None = None) -> torch.Tensor:
    """N × 4D: [before, after, after − before, instruction] per sample (instr: other instructions)."""
    rows = torch.arange(len(table))
    before = torch.cat([table.before[s][rows].float().reshape(len(table), -1) for s in images], 1)
    after = torch.cat([table.after[s][rows].float().reshape(len(table), -1) for s in images], 1)
    idx = table.instr_idx if instr is None else instr
    lang = table.texts[text][idx].float().reshape(len(idx), -1)
    return torch.cat([before, after, after - before, lang], 1)


class XiaoClassifier:
    def __init__(self, images: list[str], text: str, cfg: XiaoConfig = XiaoConfig()):
        self.images, self.text, self.cfg = images, text, cfg
        self.net = None
        self.mean = self.std = None
        self.temperature = 1.0
        self.history: dict = {}

    def _x(self, table, instr=None) -> torch.Tensor:
        return (inputs(table, self.images, self.text, instr) - self.mean) / self.std

    def fit(self, train, valid, seed: int) -> "XiaoClassifier":
        if train.labels is None or valid.labels is None:
            raise SpomError("the Xiao et al. baseline trains on labelled train and valid splits")
        cfg = self.cfg
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        raw = inputs(train, self.images, self.text)
        self.mean, self.std = raw.mean(0), raw.std(0).clamp(min=1e-6)
        x, y = (raw - self.mean) / self.std, train.labels.long()
        xv, yv = self._x(valid), valid.labels.long()
        self.net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], cfg.hidden), torch.nn.ReLU(),
                                       torch.nn.Dropout(cfg.dropout), torch.nn.Linear(cfg.hidden, 2))
        opt = torch.optim.AdamW(self.net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        counts = torch.bincount(y, minlength=2).float()
        weight = counts.sum() / (2 * counts.clamp(min=1))  # class-weighted, as the main model's loss
        best, best_state, since = (-1.0, float("inf")), None, 0
        for epoch in range(cfg.epochs):
            self.net.train()
            order = torch.from_numpy(rng.permutation(len(x)))
            for i in range(0, len(x), cfg.batch_size):
                b = order[i:i + cfg.batch_size]
                loss = F.cross_entropy(self.net(x[b]), y[b], weight=weight)
                opt.zero_grad()
                loss.backward()
                opt.step()
            self.net.eval()
            with torch.no_grad():
                lv = self.net(xv)
            score = (float((lv.argmax(1) == yv).float().mean()), float(F.cross_entropy(lv, yv)))
            if score[0] > best[0] or (score[0] == best[0] and score[1] < best[1]):
                best, since = score, 0
                best_state = {k: v.clone() for k, v in self.net.state_dict().items()}
                self.history = {"best_epoch": epoch, "valid_accuracy": score[0]}
            else:
                since += 1
                if since >= cfg.patience:
                    break
        self.net.load_state_dict(best_state)
        from spom.train import fit_temperature

        self.temperature = fit_temperature(self.logits(valid), yv)
        self.history["temperature"] = self.temperature
        return self

    def logits(self, table, instr: torch.Tensor | None = None) -> torch.Tensor:
        self.net.eval()
        with torch.no_grad():
            return self.net(self._x(table, instr))

    def predict(self, table, instr: torch.Tensor | None = None) -> np.ndarray:
        """Calibrated P(success) per sample."""
        from spom.train import probs_from_logits

        return probs_from_logits(self.logits(table, instr), self.temperature)

    def instruction_sensitivity(self, table, tasks: list, threshold: float = 0.5) -> dict:
        """spom.evaluate.sensitivity_of, scored by this classifier."""
        from spom.evaluate import sensitivity_of

        def score(rows, instr):
            if instr is None:
                return self.predict(table)[rows.numpy()]
            swapped = table.instr_idx.clone()
            swapped[rows] = instr
            return self.predict(table, swapped)[rows.numpy()]

        return sensitivity_of(score, table, tasks, threshold)
