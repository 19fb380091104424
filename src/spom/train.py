"""The training recipe: the decoder (and any fine-tuned backbones) trained on the λ-representation
of the training split, selected on validation accuracy, calibrated by temperature scaling on
validation (docs/paper.md for the published settings)."""

from __future__ import annotations

import copy
import math
import random
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from spom.distributed import sum_gradients, total_over_processes, whole_batch_norm
from spom.device import autocast, resolve_device
from spom.errors import SpomError, require
from spom.features.extract import prefetched
from spom.model.bert_weights import load_encoder
from spom.model.repformer import DecoderConfig, LambdaRepformer
from spom.representation.assemble import FeatureTable
from spom.representation.pool import BackbonePool
from spom.threads import spare_core

OPTIMIZERS = ("adam", "adamw")
SCHEDULES = ("constant", "cosine")


@dataclass
class TrainConfig:
    """The defaults are the offline preset's (presets/offline.toml); presets/paper.toml holds the
    public code's (Adam 1e-6, coupled L2 0.1, batch 32, 150 epochs)."""

    epochs: int = 60
    batch_size: int = 32
    optimizer: str = "adamw"  # "adam": coupled L2, as the public code's Adam(weight_decay=0.1); "adamw": decoupled
    lr: float = 3e-4
    # "cosine": every learning rate falls from its value to 0 over the run's steps (half a
    # cosine), so the last epochs settle instead of jumping between minima.
    schedule: str = "constant"
    weight_decay: float = 0.01
    # Fraction of each batch's successes re-paired with another task's instruction (nearest in
    # language space, so antonyms first) and labelled failure, as SP-RT-1 built its negatives.
    swap_augment: float = 0.25
    # Instruction grounding: each success left true is also asked with one of its swap
    # candidates (antonym / nearest other task), and its logit margin s = z_success - z_failure
    # must exceed the swapped one's by grounding_margin (hinge, weight grounding_weight), on top
    # of the cross-entropy. 0: off.
    grounding_margin: float = 1.0
    grounding_weight: float = 1.0
    # Paraphrase consistency: each sample asked with one of its task's sentences is asked again
    # with another that a success of its task has; the squared difference of the two success
    # margins, times this weight, joins the loss. 0: off.
    paraphrase_weight: float = 0.0
    seed: int = 0
    # Image backbones fine-tuned end to end with the decoder (the paper's unfrozen table; no
    # feature cache for them), at their own small learning rate.
    unfreeze: list[str] = field(default_factory=list)
    backbone_lr: float = 1e-5

    def __post_init__(self):
        for name, low in (("epochs", 1), ("batch_size", 2), ("seed", 0)):  # BatchNorm needs two samples
            v = getattr(self, name)
            require(isinstance(v, int) and not isinstance(v, bool) and v >= low, f"train.{name}",
                    f"must be an integer of at least {low}", v)
        require(self.schedule in SCHEDULES, "train.schedule", f"must be one of {', '.join(SCHEDULES)}",
                self.schedule)
        require(self.optimizer in OPTIMIZERS, "train.optimizer", f"must be one of {', '.join(OPTIMIZERS)}",
                self.optimizer)
        for name in ("lr", "backbone_lr"):
            v = getattr(self, name)
            require(_number(v) and math.isfinite(v) and v > 0, f"train.{name}", "must be a positive number", v)
        require(_number(self.weight_decay) and math.isfinite(self.weight_decay) and self.weight_decay >= 0,
                "train.weight_decay", "must be a number of at least 0", self.weight_decay)
        require(_number(self.swap_augment) and 0.0 <= self.swap_augment < 1.0, "train.swap_augment",
                "must be a number in [0, 1)", self.swap_augment)
        for name in ("grounding_margin", "grounding_weight", "paraphrase_weight"):
            v = getattr(self, name)
            require(_number(v) and math.isfinite(v) and v >= 0, f"train.{name}", "must be a number of at least 0", v)
        require(isinstance(self.unfreeze, list) and all(isinstance(n, str) and n for n in self.unfreeze),
                "train.unfreeze", "must be a list of backbone names", self.unfreeze)


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def on_device(inputs: tuple, device: torch.device) -> tuple:
    """A batch (table.batch) moved to the model's device; the table itself stays on the CPU.
    To a GPU through pinned memory, so the copy runs asynchronously."""
    if device.type == "cpu":
        return inputs
    pin = device.type == "cuda"

    def move(t):
        return (t.pin_memory() if pin else t).to(device, non_blocking=pin)

    before, after, texts, mask = inputs
    return ({k: move(v) for k, v in before.items()}, {k: move(v) for k, v in after.items()},
            {k: move(v) for k, v in texts.items()}, move(mask))


@torch.no_grad()
def predict_logits(model: LambdaRepformer, table: FeatureTable, batch_size: int | None = None,
                   precision: str = "fp32", rows: torch.Tensor | None = None,
                   instr: torch.Tensor | None = None) -> torch.Tensor:
    """Logits of every sample (or of `rows`, optionally paired with other instructions `instr`),
    on the CPU, computed on the model's device."""
    if batch_size is None:  # pixels run through a backbone: smaller batches bound the memory
        batch_size = 32 if table.layout.fine_tuned else 256
    rows = torch.arange(len(table)) if rows is None else rows
    model.eval()
    device = model.device
    out = []
    for i in range(0, len(rows), batch_size):
        batch = table.batch(rows[i:i + batch_size], None if instr is None else instr[i:i + batch_size])
        with autocast(device, precision):
            logits = model(*on_device(batch, device))
        out.append(logits.float().cpu())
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
    means = [t.mean(1) for t in table.texts.values()]
    if len({m.shape[-1] for m in means}) == 1:  # one width: the sources' mean vector
        pooled = F.normalize(torch.stack(means, 0).mean(0), dim=-1)
    else:  # sources of different widths: each normalised, side by side
        pooled = F.normalize(torch.cat([F.normalize(m, dim=-1) for m in means], -1), dim=-1)
    sim = pooled @ pooled.T
    good_for = success_instructions(table, tasks)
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


def success_instructions(table: FeatureTable, tasks: list[str | None]) -> dict[str | None, set[int]]:
    """Each task's instructions that a success of it is asked with (none without labels)."""
    good_for: dict[str | None, set[int]] = {}
    if table.labels is None:
        return good_for
    for i, task in enumerate(tasks):
        if int(table.labels[i]) == 1:
            good_for.setdefault(task, set()).add(int(table.instr_idx[i]))
    return good_for


def paraphrase_candidates(table: FeatureTable, tasks: list[str | None]) -> list[list[int]]:
    """For each sample asked with one of its task's sentences (one that a success of its task
    has: not a swap), that task's other such sentences; else (or without a task name) none."""
    good_for = success_instructions(table, tasks)
    out = []
    for i, task in enumerate(tasks):
        own = int(table.instr_idx[i])
        same = good_for.get(task, set()) if task is not None else set()
        out.append(sorted(same - {own}) if own in same else [])
    return out


def make_optimizer(model: LambdaRepformer, cfg: TrainConfig):
    groups = model.param_groups(cfg.lr, cfg.weight_decay, cfg.backbone_lr)
    if cfg.optimizer == "adam":  # coupled L2, as the public code's torch.optim.Adam(weight_decay=0.1)
        return torch.optim.Adam(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)


def grad_scaler(device: torch.device, precision: str) -> torch.amp.GradScaler:
    # fp16 gradients underflow without loss scaling; bf16 and fp32 need none.
    return torch.amp.GradScaler(device.type, enabled=precision == "fp16")


def optimiser_step(model, opt, scaler, loss, group=None) -> None:
    """One update from `loss`: gradients (scaled for fp16), summed over the processes of a
    torchrun group, then the optimiser's step. Training and the cost probe take the same one."""
    opt.zero_grad()
    scaler.scale(loss).backward()
    if group is not None:
        sum_gradients(model)
    scaler.step(opt)
    scaler.update()


def make_model(decoder: DecoderConfig, table: FeatureTable, pool: BackbonePool | None = None) -> LambdaRepformer:
    """A fresh model for the table's layout; its fine-tuned backbones are fresh copies of the
    pool's (each seed starts from the pretrained weights)."""
    backbones = {n: copy.deepcopy(pool.get(n)) for n in table.layout.fine_tuned}
    model = LambdaRepformer(decoder, table.layout, backbones)
    if decoder.init:
        model.decoder_weights = load_encoder(model.single.encoder, decoder.init)
    return model


def projected_seconds(decoder: DecoderConfig, cfg: TrainConfig, train: FeatureTable, valid: FeatureTable,
                      pool: BackbonePool | None = None, device="cpu", precision: str = "fp32",
                      limit_s: float | None = None) -> tuple[float, float, bool]:
    """(seconds one seed's training would take, seconds of one full batch's step, whether that
    is only a lower bound): training steps are timed after a warm-up and multiplied by the
    batches of cfg.epochs epochs of training plus validation (a forward pass, a third of a step).
    A step of 4 samples comes first: no full batch is faster, so where it alone projects beyond
    limit_s that lower bound is the answer (a model too large to train here costs seconds to
    turn down, not a full batch). Otherwise the faster of two full-batch steps. The model and its
    optimiser are the probe's own: the run starts from scratch."""
    device = resolve_device(device)
    model = make_model(decoder, train, pool).to(device).train()
    opt, scaler = make_optimizer(model, cfg), grad_scaler(device, precision)
    batches = math.ceil(len(train) / cfg.batch_size) + math.ceil(len(valid) / cfg.batch_size) / 3

    def step(n: int) -> float:
        idx = torch.arange(min(n, len(train)))
        started = time.perf_counter()
        with autocast(device, precision):
            loss = F.cross_entropy(model(*on_device(train.batch(idx), device)).float(), train.labels[idx].to(device))
        optimiser_step(model, opt, scaler, loss)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter() - started

    step(4)  # warm-up: first-call allocations and kernel choices
    small = step(4)
    if limit_s is not None and cfg.epochs * batches * small > limit_s:
        return cfg.epochs * batches * small, small, True
    full = min(step(cfg.batch_size), step(cfg.batch_size))
    return cfg.epochs * batches * full, full, False


def epoch_batches(train: FeatureTable, cfg: TrainConfig, rng: np.random.Generator, candidates,
                  paraphrases=None) -> list:
    """One epoch's batches in training order: (sample indices, instruction indices), targets,
    asked, grounded. A fraction cfg.swap_augment of the successes get one of their swap
    candidates' instructions and the label failure. With grounding, the successes left true
    (asked[:grounded]) are asked again after the batch's own rows (instruction len(targets) + k
    asks of sample asked[k]), each with one of its swap candidates' instructions; with
    `paraphrases` (paraphrase_candidates), the rows still in their own words (asked[grounded:])
    follow, each in another sentence of its task: n samples, n + len(asked) instructions (the
    model's image_rows: image_rows(n, asked))."""
    order = torch.from_numpy(rng.permutation(len(train)))
    out = []
    for start in range(0, len(order), cfg.batch_size):
        idx = order[start:start + cfg.batch_size]
        if len(idx) < 2:  # BatchNorm needs two samples
            continue
        instr = train.instr_idx[idx].clone()
        target = train.labels[idx].clone()
        if candidates is not None:
            for j, i in enumerate(idx.tolist()):
                if target[j] == 1 and candidates[i] and rng.random() < cfg.swap_augment:
                    instr[j] = candidates[i][rng.integers(len(candidates[i]))]
                    target[j] = 0
        pairs = torch.zeros(0, dtype=torch.long)
        if cfg.grounding_margin > 0:
            pairs = torch.tensor([j for j, i in enumerate(idx.tolist()) if target[j] == 1 and candidates[i]],
                                 dtype=torch.long)
            swapped = [candidates[i][rng.integers(len(candidates[i]))] for i in idx[pairs].tolist()]
            instr = torch.cat([instr, torch.tensor(swapped, dtype=instr.dtype)])
        para = torch.zeros(0, dtype=torch.long)
        if paraphrases is not None:  # rows still asked with their own sentence, then another of their task's
            para = torch.tensor([j for j, i in enumerate(idx.tolist())
                                 if int(instr[j]) == int(train.instr_idx[i]) and paraphrases[i]], dtype=torch.long)
            said = [paraphrases[i][rng.integers(len(paraphrases[i]))] for i in idx[para].tolist()]
            instr = torch.cat([instr, torch.tensor(said, dtype=instr.dtype)])
        out.append(((idx, instr), target, torch.cat([pairs, para]), len(pairs)))
    return out


def image_rows(n: int, pairs: torch.Tensor) -> torch.Tensor | None:
    """The image row of each instruction of an epoch_batches batch: its own, then the pairs'."""
    return torch.cat([torch.arange(n), pairs]) if len(pairs) else None


def success_margin(logits: torch.Tensor) -> torch.Tensor:
    """z_success − z_failure of each row, in fp32: what the grounding hinge and paraphrase
    consistency compare."""
    return (logits[:, 1] - logits[:, 0]).float()


def paraphrase_loss(logits: torch.Tensor, first: int, rows: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """The squared difference of each row's success margin (rows[k]) and its paraphrase's (row
    first + k): their mean, times the weight."""
    s = success_margin(logits)
    return cfg.paraphrase_weight * (s[rows] - s[first:first + len(rows)]).pow(2).mean()


def grounding_loss(logits: torch.Tensor, n: int, pairs: torch.Tensor, cfg: TrainConfig,
                   of: int | None = None) -> torch.Tensor:
    """The hinge on the success margins of each true success (row pairs[k]) and of itself
    asked with a swapped instruction (row n + k): their mean, or with `of` (a process's share of
    a batch's pairs) their sum over all `of` pairs of the batch."""
    s = success_margin(logits)
    hinge = F.relu(cfg.grounding_margin - (s[pairs] - s[n:n + len(pairs)]))
    return cfg.grounding_weight * (hinge.mean() if of is None else hinge.sum() / of)


def _process_share(batch, group):
    """This process's part of an epoch_batches batch: its contiguous slice of the batch's samples
    and their instructions, then the pair instructions of the successes in it (renumbered into
    the slice)."""
    (idx, instr), target, pairs, _ = batch  # no paraphrase asks here (fit refuses them)
    n = len(target)
    mine = group.share(n)
    keep = torch.tensor([k for k, p in enumerate(pairs.tolist()) if mine.start <= p < mine.stop], dtype=torch.long)
    return (idx[mine], torch.cat([instr[:n][mine], instr[n + keep]])), (target, mine), \
        (pairs[keep] - mine.start, len(pairs)), None


def set_schedule(opt, base: list[float], cfg: TrainConfig, progress: float) -> None:
    """Each parameter group's learning rate at `progress` (0 → 1) through the run's steps."""
    f = 0.5 * (1 + math.cos(math.pi * progress)) if cfg.schedule == "cosine" else 1.0
    for g, lr in zip(opt.param_groups, base):
        g["lr"] = lr * f


def fit(decoder: DecoderConfig, cfg: TrainConfig, train: FeatureTable, valid: FeatureTable,
        train_tasks: list[str | None], progress: bool = True, desc: str = "train",
        pool: BackbonePool | None = None, device="cpu", precision: str = "fp32",
        on_epoch=None, group=None, prefetch: bool | None = None) -> tuple[LambdaRepformer, dict]:
    """Train one model on `device` at `precision`; returns the best-validation-accuracy model
    and its history. With fine-tuned backbones, the tables hold their pixels and the pool
    supplies the backbones. on_epoch(record) is called after every epoch (metrics.jsonl).
    group: this process's spom.distributed.Group when several train the model together.
    prefetch: read the next batch in a thread while this one trains (default: where a core is
    free for that thread, spom.threads.spare_core)."""
    if cfg.paraphrase_weight > 0 and group is not None:
        raise SpomError("train.paraphrase_weight: not with several processes training one model yet (torchrun)")
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    device = resolve_device(device)
    model = make_model(decoder, train, pool).to(device)  # initialised on the CPU: the same weights anywhere
    if group is not None:
        whole_batch_norm(model)
    opt = make_optimizer(model, cfg)
    base_lr = [g["lr"] for g in opt.param_groups]
    scaler = grad_scaler(device, precision)
    y = train.labels
    n_pos = float(y.sum())
    n_neg = float(len(y)) - n_pos
    # Inverse-frequency class weights N/N_c, counted after the expected swap relabelling.
    s = cfg.swap_augment
    counts = torch.tensor([n_neg + s * n_pos, (1 - s) * n_pos]).clamp(min=1.0)
    weights = (counts.sum() / counts).to(device)
    candidates = swap_candidates(train, train_tasks) if cfg.swap_augment > 0 or cfg.grounding_margin > 0 else None
    paraphrases = paraphrase_candidates(train, train_tasks) if cfg.paraphrase_weight > 0 else None
    best = {"valid_accuracy": -1.0, "epoch": -1}
    best_state = None
    history = []
    bar = tqdm(range(cfg.epochs), desc=desc, unit="epoch", disable=None if progress else True, leave=False)
    for epoch in bar:
        started = time.perf_counter()
        model.train()
        total = 0.0
        # The next batch's features are read (from the feature store: disk) while this one trains.
        batches = epoch_batches(train, cfg, rng, candidates, paraphrases)
        if group is not None:  # this process's slice of each batch (every slice non-empty)
            batches = [_process_share(b, group) for b in batches if len(b[1]) >= group.world]
        loaded = prefetched(batches, lambda b: train.batch(*b[0]), spare_core(device) if prefetch is None else prefetch)
        for step, (((idx, _), target, asked, grounded), inputs) in enumerate(loaded):
            set_schedule(opt, base_lr, cfg, (epoch + step / len(batches)) / cfg.epochs)
            rows = image_rows(len(idx), asked if group is None else asked[0])
            with autocast(device, precision):
                logits = model(*on_device(inputs, device), None if rows is None else rows.to(device))
                if group is None:
                    n = len(target)
                    pairs, para = asked[:grounded], asked[grounded:]
                    loss = F.cross_entropy(logits[:n].float(), target.to(device), weight=weights)
                    if len(pairs):
                        loss = loss + grounding_loss(logits, n, pairs.to(device), cfg)
                    if len(para):
                        loss = loss + paraphrase_loss(logits, n + len(pairs), para.to(device), cfg)
                else:  # the whole batch's loss: this slice's weighted sum over all weights, its pairs' over all pairs
                    whole, mine = target[0].to(device), target[1]
                    m = mine.stop - mine.start
                    loss = F.cross_entropy(logits[:m].float(), whole[mine], weight=weights, reduction="sum") \
                        / weights[whole].sum()
                    pairs, of = asked  # this slice's pairs, and how many the whole batch has
                    if of:
                        loss = loss + grounding_loss(logits, m, pairs.to(device), cfg, of=of)
            optimiser_step(model, opt, scaler, loss, group)
            total += loss.item() * (len(target) if group is None else len(target[0]))
        if group is not None:
            total = total_over_processes(total, device)
        if not math.isfinite(total):  # the weights are NaN from here on: nothing left to select
            raise SpomError(f"{desc}: training diverged (loss {total / len(train)} in epoch {epoch}); "
                            f"lower train.lr (now {cfg.lr})")
        val_logits = predict_logits(model, valid, precision=precision)
        val_acc = float((val_logits.argmax(1) == valid.labels).float().mean())
        history.append({"epoch": epoch, "loss": total / len(train), "valid_accuracy": val_acc})
        if on_epoch is not None:
            on_epoch({**history[-1], "lr": opt.param_groups[0]["lr"],
                      "seconds": round(time.perf_counter() - started, 3)})
        if val_acc > best["valid_accuracy"]:
            best = {"valid_accuracy": val_acc, "epoch": epoch}
            best_state = copy.deepcopy(model.state_dict())
        bar.set_postfix(loss=f"{total / len(train):.3f}", val=f"{val_acc:.3f}", best=f"{best['valid_accuracy']:.3f}")
    bar.close()
    model.load_state_dict(best_state)
    model.eval()
    temperature = fit_temperature(predict_logits(model, valid, precision=precision), valid.labels)
    return model, {"best": best, "history": history, "temperature": temperature,
                   "decoder_weights": model.decoder_weights}
