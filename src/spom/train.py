"""Training on cached frozen features (on pixels for fine-tuned backbones, finetune.py): model
selection on validation accuracy, temperature calibration on validation, test evaluated with the
selected model, mean ± std over seeds."""

from __future__ import annotations

import copy
import random

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from spom.features.table import PIXELS, Encoders, FeatureTable
from spom.finetune import FineTuned, decoder_shapes
from spom.model.config import DecoderConfig, TrainConfig
from spom.model.repformer import LambdaRepformer


def shapes(table: FeatureTable) -> tuple[dict, dict]:
    image = {s: tuple(t.shape[1:]) for s, t in table.before.items()}
    text = {s: tuple(t.shape[1:]) for s, t in table.texts.items()}
    return image, text


def batch_inputs(table: FeatureTable, idx: torch.Tensor, instr: torch.Tensor | None = None):
    """The model's inputs for samples idx (optionally with other instructions)."""
    instr = table.instr_idx[idx] if instr is None else instr
    return ({s: t[idx] for s, t in table.before.items()}, {s: t[idx] for s, t in table.after.items()},
            {s: t[instr] for s, t in table.texts.items()}, table.text_mask[instr])


@torch.no_grad()
def predict_logits(model: LambdaRepformer, table: FeatureTable, batch_size: int | None = None) -> torch.Tensor:
    if batch_size is None:  # pixels run through a backbone: smaller batches bound the memory
        batch_size = 32 if any(s.startswith(PIXELS) for s in table.before) else 256
    model.eval()
    out = [model(*batch_inputs(table, torch.arange(i, min(i + batch_size, len(table)))))
           for i in range(0, len(table), batch_size)]
    return torch.cat(out) if out else torch.zeros(0, 2)


def probs_from_logits(logits: torch.Tensor, temperature: float = 1.0) -> np.ndarray:
    return torch.softmax(logits / temperature, dim=1)[:, 1].numpy().astype(np.float64)


def fit_temperature(logits: torch.Tensor, labels: torch.Tensor) -> float:
    """Temperature scaling (Guo et al. 2017) by grid search on validation NLL: the class-weighted
    loss skews raw probabilities, and a single scalar keeps the ranking unchanged."""
    grid = torch.exp(torch.linspace(-3, 3, 121))
    nll = torch.stack([F.cross_entropy(logits / t, labels) for t in grid])
    return float(grid[int(nll.argmin())])


def swap_candidates(table: FeatureTable, tasks: list[str | None], k: int = 3) -> list[list[int]]:
    """For each sample, the k instructions nearest in language space (antonyms first) that are
    never a successful instruction of its task. Without task names, any other instruction."""
    pooled = torch.stack([t.mean(1) for t in table.texts.values()], 0).mean(0)
    pooled = F.normalize(pooled, dim=-1)
    sim = pooled @ pooled.T
    good_for: dict[str | None, set[int]] = {}
    for i, task in enumerate(tasks):
        if table.labels is not None and int(table.labels[i]) == 1:
            good_for.setdefault(task, set()).add(int(table.instr_idx[i]))
    by_task: dict[tuple, list[int]] = {}
    out = []
    for i, task in enumerate(tasks):
        own = int(table.instr_idx[i])
        key = (task, own)
        if key not in by_task:
            banned = good_for.get(task, set()) | {own} if task is not None else {own}
            order = torch.argsort(sim[own], descending=True).tolist()
            by_task[key] = [j for j in order if j not in banned][:k]
        out.append(by_task[key])
    return out


def make_optimizer(model, cfg: TrainConfig):
    params = model.param_groups(cfg.lr, cfg.weight_decay, cfg.backbone_lr) \
        if isinstance(model, FineTuned) else model.parameters()
    if cfg.optimizer == "adam":  # coupled L2, as the public code's torch.optim.Adam(weight_decay=0.1)
        return torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)


def make_model(decoder: DecoderConfig, cfg: TrainConfig, table: FeatureTable, encoders: Encoders | None):
    """The decoder alone on cached features, or wrapped with fresh copies of the backbones that
    cfg.unfreeze fine-tunes (each seed starts from the pretrained weights)."""
    image, text = shapes(table)
    if not cfg.unfreeze:
        return LambdaRepformer(decoder, image, text)
    backbones = {n: copy.deepcopy(encoders.get(n)) for n in cfg.unfreeze}
    return FineTuned(LambdaRepformer(decoder, decoder_shapes(image, encoders.rep, backbones), text),
                     encoders.rep, backbones)


def fit(decoder: DecoderConfig, cfg: TrainConfig, train: FeatureTable, valid: FeatureTable,
        train_tasks: list[str | None], progress: bool = True, desc: str = "train",
        encoders: Encoders | None = None) -> tuple[LambdaRepformer | FineTuned, dict]:
    """Train one model; returns the best-validation-accuracy model and its history. With
    cfg.unfreeze, the tables hold those backbones' pixels and encoders supplies the backbones."""
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = make_model(decoder, cfg, train, encoders)
    opt = make_optimizer(model, cfg)
    y = train.labels
    n_pos = float(y.sum())
    n_neg = float(len(y)) - n_pos
    # Inverse-frequency class weights N/N_c, counted after the expected swap relabelling.
    s = cfg.swap_augment
    counts = torch.tensor([n_neg + s * n_pos, (1 - s) * n_pos]).clamp(min=1.0)
    weights = counts.sum() / counts
    candidates = swap_candidates(train, train_tasks) if s > 0 else None
    best = {"valid_accuracy": -1.0, "epoch": -1}
    best_state = None
    history = []
    bar = tqdm(range(cfg.epochs), desc=desc, unit="epoch", disable=not progress, leave=False)
    for epoch in bar:
        model.train()
        order = torch.from_numpy(rng.permutation(len(train)))
        total = 0.0
        for start in range(0, len(order), cfg.batch_size):
            idx = order[start:start + cfg.batch_size]
            if len(idx) < 2:  # BatchNorm needs two samples
                continue
            instr = train.instr_idx[idx].clone()
            target = y[idx].clone()
            if candidates is not None:
                for j, i in enumerate(idx.tolist()):
                    if target[j] == 1 and candidates[i] and rng.random() < s:
                        instr[j] = candidates[i][rng.integers(len(candidates[i]))]
                        target[j] = 0
            logits = model(*batch_inputs(train, idx, instr))
            loss = F.cross_entropy(logits, target, weight=weights)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        val_logits = predict_logits(model, valid)
        val_acc = float((val_logits.argmax(1) == valid.labels).float().mean())
        history.append({"epoch": epoch, "loss": total / len(train), "valid_accuracy": val_acc})
        if val_acc > best["valid_accuracy"]:
            best = {"valid_accuracy": val_acc, "epoch": epoch}
            best_state = copy.deepcopy(model.state_dict())
        bar.set_postfix(loss=f"{total / len(train):.3f}", val=f"{val_acc:.3f}", best=f"{best['valid_accuracy']:.3f}")
    bar.close()
    model.load_state_dict(best_state)
    model.eval()
    temperature = fit_temperature(predict_logits(model, valid), valid.labels)
    return model, {"best": best, "history": history, "temperature": temperature}
