"""One training epoch from cached features vs one that recomputes the features, offline preset.

    cached      fit(epochs=1) on a FeatureTable built beforehand (what spom does)
    recompute   episode_features(train split, no cache) — encode every image and instruction —
                then the same fit(epochs=1)

Both include fit's per-epoch validation pass and best-model copy; the validation table is
shared (built once), so the recompute side is if anything flattered. Rounds interleave the
two; figures are medians, the ratio is the median of per-round ratios.

Then the paper-size decoder's training step (d 512, 4+4 layers, FF 2048; the paper's 201 image
tokens and 3 language tokens at their real widths, random inputs; batch 32, forward + backward
+ Adam step) with cross-attention (the public code) and with self-attention (the ablation).

Then the grounding hinge's second asking of each success: an offline-preset training step at
batch 32 + 12 pair rows (the demo's share of successes left true) with the pairs' images sent
through the image side again vs once (image_rows: LambdaRepformer.forward).

Last, the cost of `--unfreeze`: an offline-preset training step at batch 32 on cached features
vs the same step fine-tuning EfficientNet-Lite0 on 224×224 pixels (64 images a step).

    python benchmarks/bench_training.py [--quick]
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

from _common import PAPER_IMAGE, PAPER_TEXT, median, parse_args, report, synthetic_dataset, timed

from spom.data.layout import read_dataset
from spom.experiment import resolve_representation
from spom.features.cache import FeatureCache
from spom.model.repformer import LambdaRepformer
from spom.presets import get_preset
from spom.representation import TokenLayout
from spom.representation.assemble import episode_features
from spom.representation.pool import BackbonePool
from spom.train import fit, make_optimizer


def finetune_steps(batch: int, rounds: int) -> dict:
    """Offline-preset training step seconds: decoder on features vs fine-tuning the backbone."""
    import torch
    import torch.nn.functional as F

    from spom.representation.layout import pixel_key, pooled_tokens

    preset, g = get_preset("offline"), torch.Generator().manual_seed(0)
    rep = preset.representation.without_nr()
    name = rep.image_backbones()[0]
    bb = BackbonePool(rep).get(name)

    def shape_of(slot, source):
        if slot == "language":
            return {"minilm-l6:tokens": (16, 384), "minilm-l6:pooled": (1, 384)}[source]
        tokens, dim = bb.outputs[source.rpartition(":")[2]]
        return pooled_tokens(tokens, source.rpartition(":")[2], rep.grid_pool), dim

    frozen_layout = TokenLayout.build(rep, shape_of)
    tuned_layout = TokenLayout.build(rep, shape_of, [name])
    image, text = frozen_layout.image_shapes(), frozen_layout.text_shapes()
    texts = {s: torch.randn(batch, *shape, generator=g) for s, shape in text.items()}
    mask, y = torch.ones(batch, 17, dtype=torch.bool), torch.arange(batch) % 2
    feats = [{s: torch.randn(batch, *shape, generator=g) for s, shape in image.items()} for _ in range(2)]
    pixels = [{pixel_key(name): torch.rand(batch, 3, bb.size, bb.size, generator=g) * 2 - 1} for _ in range(2)]
    frozen = LambdaRepformer(preset.decoder, frozen_layout)
    tuned = LambdaRepformer(preset.decoder, tuned_layout, {name: bb})
    cfg = dataclasses.replace(preset.train, unfreeze=[name])
    steps = {}
    for label, model, inputs in (("frozen", frozen, feats), ("unfrozen", tuned, pixels)):
        opt = make_optimizer(model.train(), cfg)

        def step(model=model, opt=opt, inputs=inputs):
            loss = F.cross_entropy(model(*inputs, texts, mask), y)
            opt.zero_grad()
            loss.backward()
            opt.step()

        step()  # warm-up
        steps[label] = step
    times = {a: [] for a in steps}
    for _ in range(rounds):
        for a, step in steps.items():
            times[a].append(timed(step)[0])
    return {"batch": batch, "step_s": times, "step_median_s": {a: median(t) for a, t in times.items()}}


def decoder_steps(batch: int, rounds: int) -> dict:
    """Training step seconds of the paper-size decoder, cross vs self attention, interleaved."""
    import torch
    import torch.nn.functional as F

    preset, g = get_preset("paper"), torch.Generator().manual_seed(0)
    inputs = [{s: torch.randn(batch, *shape, generator=g) for s, shape in PAPER_IMAGE.items()} for _ in range(2)]
    texts = {s: torch.randn(batch, *shape, generator=g) for s, shape in PAPER_TEXT.items()}
    mask, y = torch.ones(batch, len(PAPER_TEXT), dtype=torch.bool), torch.arange(batch) % 2
    steps, params = {}, {}
    for attention in ("cross", "self"):
        model = LambdaRepformer(dataclasses.replace(preset.decoder, attention=attention),
                                TokenLayout.from_shapes(PAPER_IMAGE, PAPER_TEXT))
        opt = make_optimizer(model.train(), preset.train)

        def step(model=model, opt=opt):
            loss = F.cross_entropy(model(*inputs, texts, mask), y)
            opt.zero_grad()
            loss.backward()
            opt.step()

        step()  # warm-up
        steps[attention], params[attention] = step, sum(p.numel() for p in model.parameters())
    times = {a: [] for a in steps}
    for _ in range(rounds):
        for a, step in steps.items():
            times[a].append(timed(step)[0])
    return {"batch": batch, "params": params, "step_s": times,
            "step_median_s": {a: median(t) for a, t in times.items()}}


def grounding_steps(batch: int, pairs: int, rounds: int) -> dict:
    """Forward + backward seconds of the offline λ-Repformer on batch + pairs instructions, the
    pairs' images repeated vs shared through image_rows, interleaved."""
    import torch

    preset, g = get_preset("offline"), torch.Generator().manual_seed(0)
    image, text = {"efficientnet-lite0-stage3:pooled": (1, 1280), "efficientnet-lite0-stage3:grid": (4, 40)}, \
        {"minilm-l6:tokens": (16, 384), "minilm-l6:pooled": (1, 384)}
    model = LambdaRepformer(preset.decoder, TokenLayout.from_shapes(image, text)).train()
    before, after = ({s: torch.randn(batch, *shape, generator=g) for s, shape in image.items()} for _ in range(2))
    texts = {s: torch.randn(batch + pairs, *shape, generator=g) for s, shape in text.items()}
    mask = torch.ones(batch + pairs, 17, dtype=torch.bool)
    rows = torch.cat([torch.arange(batch), torch.arange(pairs)])
    steps = {"repeated": lambda: model({k: t[rows] for k, t in before.items()}, {k: t[rows] for k, t in after.items()},
                                       texts, mask).sum().backward(),
             "shared": lambda: model(before, after, texts, mask, rows).sum().backward()}
    for step in steps.values():
        step()  # warm-up
    times = {a: [] for a in steps}
    for _ in range(rounds):
        for a, step in steps.items():
            times[a].append(timed(step)[0])
    return {"batch": batch, "pairs": pairs, "step_s": times, "step_median_s": {a: median(t) for a, t in times.items()}}


def main():
    args = parse_args(__doc__.splitlines()[0])
    started = time.perf_counter()
    counts, rounds = ({"train": 12, "valid": 4}, 1) if args.quick else ({"train": 200, "valid": 50}, 3)
    with tempfile.TemporaryDirectory(prefix="spom-bench-training-") as tmp:
        ds = read_dataset(synthetic_dataset(Path(tmp) / "data", counts))
        preset = resolve_representation(get_preset("offline"), ds)  # no narratives here: SR + language
        epochs = preset.train.epochs  # a whole run of the preset, projected from one epoch
        train_cfg = dataclasses.replace(preset.train, epochs=1)
        encoders = BackbonePool(preset.representation)
        encoders.ids()  # load the backbones outside the timings
        train_eps, tasks = ds.split("train"), [e.task for e in ds.split("train")]
        cache = FeatureCache(Path(tmp) / "cache")
        build_s, train = timed(episode_features, encoders, train_eps, cache, False)
        valid = episode_features(encoders, ds.split("valid"), cache, False)

        def cached_epoch():
            fit(preset.decoder, train_cfg, train, valid, tasks, progress=False)

        def recompute_epoch():
            table = episode_features(encoders, train_eps, None, False)
            fit(preset.decoder, train_cfg, table, valid, tasks, progress=False)

        cached_epoch()  # warm-up
        t_cached, t_recompute, ratios = [], [], []
        for _ in range(rounds):
            t_cached.append(timed(cached_epoch)[0])
            t_recompute.append(timed(recompute_epoch)[0])
            ratios.append(t_recompute[-1] / t_cached[-1])

    dec = decoder_steps(2 if args.quick else 32, 1 if args.quick else 3)
    ft = finetune_steps(2 if args.quick else 32, 1 if args.quick else 3)
    gr = grounding_steps(32, 12, 3 if args.quick else 30)
    ft_ratio = ft["step_median_s"]["unfrozen"] / ft["step_median_s"]["frozen"]
    n = counts["train"]
    rows = [("train / valid episodes", f"{n} / {counts['valid']}"), ("rounds", rounds),
            ("first feature build, cold cache (s)", build_s),
            ("epoch from cache (s)", median(t_cached)),
            ("epoch recomputing features (s)", median(t_recompute)),
            ("recompute / cached (median ratio)", median(ratios)),
            ("cached epoch (samples/s)", n / median(t_cached)),
            ("noise: cached epoch max / min", max(t_cached) / min(t_cached)),
            (f"{epochs}-epoch preset: cached (min)", epochs * median(t_cached) / 60),
            (f"{epochs}-epoch preset: recompute (min)", epochs * median(t_recompute) / 60),
            ("paper decoder, cross: params (M)", dec["params"]["cross"] / 1e6),
            ("paper decoder, self: params (M)", dec["params"]["self"] / 1e6),
            (f"paper decoder, cross: step at batch {dec['batch']} (s)", dec["step_median_s"]["cross"]),
            (f"paper decoder, self: step at batch {dec['batch']} (s)", dec["step_median_s"]["self"]),
            ("paper decoder, self / cross step", dec["step_median_s"]["self"] / dec["step_median_s"]["cross"]),
            ("paper decoder, cross: 150 SP-RT-1 epochs (h)",
             150 * 11915 / dec["batch"] * dec["step_median_s"]["cross"] / 3600),
            ("hinge pairs' images repeated: step, 32 + 12 rows (s)", gr["step_median_s"]["repeated"]),
            ("hinge pairs' images shared: step, 32 + 12 rows (s)", gr["step_median_s"]["shared"]),
            ("repeated / shared step", gr["step_median_s"]["repeated"] / gr["step_median_s"]["shared"]),
            (f"offline step at batch {ft['batch']}, frozen (s)", ft["step_median_s"]["frozen"]),
            (f"offline step at batch {ft['batch']}, unfrozen EfficientNet (s)", ft["step_median_s"]["unfrozen"]),
            ("unfrozen / frozen step", ft_ratio),
            ("unfrozen: images/s (before + after)", 2 * ft["batch"] / ft["step_median_s"]["unfrozen"])]
    data = {"preset": "offline", "representation": preset.representation.to_dict(),
            "train_episodes": n, "valid_episodes": counts["valid"], "rounds": rounds,
            "feature_build_cold_s": build_s, "epoch_cached_s": t_cached,
            "epoch_recompute_s": t_recompute, "recompute_over_cached": ratios,
            "epoch_cached_median_s": median(t_cached), "epoch_recompute_median_s": median(t_recompute),
            "recompute_over_cached_median": median(ratios), "paper_decoder_training_step": dec,
            "grounding_pairs_step": gr, "offline_finetune_step": ft}
    report("training", rows, data, started, args.quick)


if __name__ == "__main__":
    main()
