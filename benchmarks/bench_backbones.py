"""The paper's backbones on this CPU: items/s and peak memory at batch 1 and 16, and the cost of
a full paper-preset feature pass per episode (2 images + the instruction).

Randomly initialised full-size architectures (the same FLOPs as the real weights), saved in
their real distribution formats to a temp folder and loaded through create_backbone, so every
figure is the user's path, preprocessing included (images 256×320, RT-1's size):

    ViT-B/16       hf-vit       (CLS + patches, 224)
    DINOv2-L/14    hf-dinov2    (shorter side 256, crop 224 → 256 patches)
    CLIP RN101     clip-rn      image tower: attention-pooled embedding + layer3 grid
    CLIP RN101     clip-rn-text text tower, 77 tokens
    BERT-base      hf-text      pooler, 16 tokens (instructions) and 128 (narratives)

Each model runs in its own child process; its resident memory is sampled every 2 ms during the
timed calls (peak RSS, the whole process: Python + torch + weights + activations). GFLOP/image
is counted by torch's FlopCounterMode on one item.

    python benchmarks/bench_backbones.py [--quick]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from _common import ROOT, median, parse_args, photo_like, report, timed

INSTRUCTION = "pick up the red block from the drawer and place it in the bowl"
NARRATIVE = ("In the image, a red block lies on a white table next to an open wooden drawer; a blue bowl "
             "stands to the right of the drawer. ") * 4


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class PeakRSS:
    """Peak resident memory while the block runs, sampled by a thread every 2 ms."""

    def __enter__(self):
        self.peak, self._run = _rss_mb(), True
        self._t = threading.Thread(target=self._sample, daemon=True)
        self._t.start()
        return self

    def _sample(self):
        while self._run:
            self.peak = max(self.peak, _rss_mb())
            time.sleep(0.002)

    def __exit__(self, *exc):
        self._run = False
        self._t.join()
        self.peak = max(self.peak, _rss_mb())


# ---- the models, saved as users get them -------------------------------------------------------

def _words() -> list[str]:
    text = (INSTRUCTION + " " + NARRATIVE).lower()
    return sorted(set(text.replace(",", " ").replace(";", " ").replace(".", " ").split()))


def _vocab_words(n: int) -> list[str]:
    """A BERT vocabulary of n entries holding the benchmark's words (one token each, as in the real one)."""
    special, words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"], _words()
    return special + words + [f"[unused{i}]" for i in range(n - len(special) - len(words))]


def save_models(folder: Path, quick: bool) -> dict[str, str]:
    """Random full-size (or, quick, tiny) models in their real formats → backbone names."""
    import torch
    from transformers import (BertConfig, BertModel, BertTokenizerFast, BitImageProcessorPil, Dinov2Config,
                              Dinov2Model, ViTConfig, ViTImageProcessorPil, ViTModel)

    from spom.backbones.clip_resnet import CLIPResNet, CLIPResNetConfig, _bytes_to_unicode
    from spom.backbones.hf import quiet_transformers

    quiet_transformers()
    torch.manual_seed(0)
    tiny = dict(hidden_size=64, num_hidden_layers=2, num_attention_heads=2, intermediate_size=128)
    ViTModel(ViTConfig(**(tiny if quick else {})), add_pooling_layer=False).save_pretrained(folder / "vit")
    ViTImageProcessorPil(size={"height": 224, "width": 224}).save_pretrained(folder / "vit")  # in21k's
    dino = (Dinov2Config(hidden_size=64, num_hidden_layers=2, num_attention_heads=2) if quick else
            Dinov2Config(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, mlp_ratio=4,
                         patch_size=14, image_size=518))  # facebook/dinov2-large
    Dinov2Model(dino).save_pretrained(folder / "dinov2")
    BitImageProcessorPil(size={"shortest_edge": 256}, crop_size={"height": 224, "width": 224}, resample=3,
                         image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225]).save_pretrained(folder / "dinov2")
    cfg = (CLIPResNetConfig(embed_dim=64, vision_layers=(1, 1, 1, 1), vision_width=16, text_width=64,
                            text_heads=1, text_layers=1) if quick else CLIPResNetConfig())  # RN101
    rn = folder / "rn101"
    rn.mkdir()
    torch.save(CLIPResNet(cfg).state_dict(), rn / "open_clip_pytorch_model.bin")
    # CLIP's BPE makes one token of each common word: merges that build the benchmark's words.
    merges = []
    for word in _words():
        parts = list(word[:-1]) + [word[-1] + "</w>"]
        while len(parts) > 1:
            merges.append((parts[0], parts[1]))
            parts = [parts[0] + parts[1]] + parts[2:]
    merges = list(dict.fromkeys(merges))
    alphabet = list(_bytes_to_unicode().values())
    vocab = alphabet + [c + "</w>" for c in alphabet] + list(dict.fromkeys("".join(m) for m in merges))
    vocab += [f"x{i}" for i in range(cfg.vocab_size - len(vocab) - 2)] + ["<|startoftext|>", "<|endoftext|>"]
    (rn / "vocab.json").write_text(json.dumps({t: i for i, t in enumerate(vocab)}))
    (rn / "merges.txt").write_text("#version: 0.2\n" + "\n".join(" ".join(m) for m in merges) + "\n")
    words = _vocab_words(30522)
    (folder / "bert").mkdir()
    (folder / "bert" / "vocab.txt").write_text("\n".join(words) + "\n")
    BertTokenizerFast(vocab_file=str(folder / "bert" / "vocab.txt")).save_pretrained(folder / "bert")
    BertModel(BertConfig(vocab_size=len(words), **(tiny if quick else {}))).save_pretrained(folder / "bert")
    return {"ViT-B/16": f"hf-vit:{folder / 'vit'}", "DINOv2-L/14": f"hf-dinov2:{folder / 'dinov2'}",
            "CLIP RN101 image": f"clip-rn:{rn}", "CLIP RN101 text": f"clip-rn-text:{rn}",
            "BERT-base @16": f"hf-text:{folder / 'bert'}", "BERT-base @128": f"hf-text:{folder / 'bert'}@128"}


# ---- one model, in a child process -------------------------------------------------------------

def child(spec: str, reps_json: str) -> None:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from spom.backbones import create_backbone

    reps = {int(k): v for k, v in json.loads(reps_json).items()}
    bb = create_backbone(spec)
    loaded = _rss_mb()
    rng = np.random.default_rng(0)
    if bb.kind == "image":
        item = lambda i: photo_like(rng, 320)[:256]  # noqa: E731 - a 256×320 RGB frame
    else:
        item = lambda i: NARRATIVE if spec.endswith("@128") else INSTRUCTION  # noqa: E731
    with FlopCounterMode(display=False) as fc:
        bb.encode([item(0)])
    out = {"gflop_per_item": fc.get_total_flops() / 1e9, "rss_loaded_mb": loaded,
           "parameters": sum(p.numel() for p in (bb.net if hasattr(bb, "net") else bb.model).parameters())}
    for b, n in reps.items():
        batch = [item(i) for i in range(b)]
        if b == 1:  # warm-up (a batch of 16 is long enough to carry its own)
            bb.encode(batch)
        with PeakRSS() as mem:
            times = [timed(bb.encode, batch)[0] for _ in range(n)]
        out[f"batch_{b}"] = {"times_s": times, "items_per_s": b / median(times), "peak_rss_mb": mem.peak}
    print(json.dumps(out))


def measure(spec: str, reps: dict) -> dict:
    path = os.pathsep.join(p for p in (str(ROOT / "benchmarks"), os.environ.get("PYTHONPATH")) if p)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": path}  # the caller's spom, if it set one
    r = subprocess.run([sys.executable, __file__, "--child", spec, json.dumps(reps)], capture_output=True,
                       text=True, env=env, timeout=3600)
    if r.returncode != 0:
        raise SystemExit(f"{spec}: child failed\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main():
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        return child(sys.argv[2], sys.argv[3])
    args = parse_args(__doc__.splitlines()[0])
    started = time.perf_counter()
    heavy = {1: 2, 16: 1} if args.quick else {1: 5, 16: 2}
    light = {1: 3, 16: 2} if args.quick else {1: 20, 16: 5}
    results, rows = {}, []
    with tempfile.TemporaryDirectory(prefix="spom-bench-backbones-") as tmp:
        print("saving random full-size models ..." if not args.quick else "saving tiny models ...", flush=True)
        specs = save_models(Path(tmp), args.quick)
        for name, spec in specs.items():
            print(f"measuring {name} ...", flush=True)
            results[name] = measure(spec, light if "BERT" in name or "text" in name else heavy)
    for name, r in results.items():
        unit = "texts" if "BERT" in name or "text" in name else "images"
        rows += [(f"{name}: parameters (M)", r["parameters"] / 1e6),
                 (f"{name}: GFLOP / item", r["gflop_per_item"]),
                 (f"{name}: batch 1 {unit}/s", r["batch_1"]["items_per_s"]),
                 (f"{name}: batch 16 {unit}/s", r["batch_16"]["items_per_s"]),
                 (f"{name}: peak RSS batch 1 / 16 (MB)",
                  f"{r['batch_1']['peak_rss_mb']:.0f} / {r['batch_16']['peak_rss_mb']:.0f}")]
    # The paper preset's feature pass per episode: before + after image through the three image
    # backbones (the RN101 image tower gives both SR grid and AR), the instruction through CLIP
    # text and BERT @16. Narratives (NR) add 2 × BERT @128 plus the narrator (not measured here).
    image = ["ViT-B/16", "DINOv2-L/14", "CLIP RN101 image"]
    text = ["CLIP RN101 text", "BERT-base @16"]
    per_item = {b: {n: 1 / results[n][f"batch_{b}"]["items_per_s"] for n in results} for b in (1, 16)}
    episode = {b: 2 * sum(per_item[b][n] for n in image) + sum(per_item[b][n] for n in text) for b in (1, 16)}
    nr_extra = {b: 2 * per_item[b]["BERT-base @128"] for b in (1, 16)}
    rows += [("paper preset, one episode, batch 1 (s)", episode[1]),
             ("paper preset, per episode at batch 16 (s)", episode[16]),
             ("  + NR BERT @128 on 2 narratives, batch 16 (s)", nr_extra[16]),
             ("SP-RT-1 (13,915 episodes) at batch 16 (h)", 13915 * episode[16] / 3600)]
    report("backbones", rows, {"models": results, "episode_s": episode, "nr_bert_extra_s": nr_extra,
                               "image_size": [256, 320]}, started, args.quick)


if __name__ == "__main__":
    main()
