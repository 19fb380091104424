"""Shared bits of the benchmarks: --quick flag, timing, medians, a printed table, JSON output.

Ratios are only quoted between things measured in the same process, back to back and repeated;
every figure is a median over the repeats. Each result file records the machine's load average,
since the project's machines are shared and noisy.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT_DIR = ROOT / "runs" / "bench"


# The paper's λ-representation (docs/paper.md; presets/paper.toml's sources): source → (tokens, width).
PAPER_IMAGE = {"vit-b16-in21k:cls": (1, 768), "dinov2-large:cls": (1, 1024), "clip-rn101:grid": (196, 1024),
               "clip-rn101:pooled": (1, 512), "nr:openai-embed:text-embedding-3-large:pooled": (1, 3072),
               "nr:bert-base-uncased@128:pooler": (1, 768)}
PAPER_TEXT = {"clip-rn101-text:pooled": (1, 512), "openai-embed:text-embedding-ada-002:pooled": (1, 1536),
              "bert-base-uncased:pooler": (1, 768)}

def parse_args(description: str) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="tiny sizes, only to check the script runs")
    return p.parse_args()


def timed(fn, *args, **kwargs) -> tuple[float, object]:
    """(seconds, result) of one call."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return time.perf_counter() - t0, out


def median(xs) -> float:
    return float(statistics.median(xs))


def percentile(xs, q: float) -> float:
    return float(np.percentile(np.asarray(xs, dtype=np.float64), q))


def matmul_gflops(n: int = 1024, repeat: int = 10) -> float:
    """fp32 matmul rate right now (median of repeat): how fast, and how busy, the machine is."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    return 2 * n**3 / median([timed(torch.mm, a, b)[0] for _ in range(repeat)]) / 1e9


def machine() -> dict:
    import torch

    return {"python": platform.python_version(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "cpus": os.cpu_count(),
            "loadavg_1_5_15": [round(x, 2) for x in os.getloadavg()],
            "matmul_gflops_at_end": round(matmul_gflops(), 1)}


def report(name: str, rows: list[tuple[str, object]], data: dict, started: float, quick: bool) -> Path:
    """Print rows as a two-column table and write data (+ machine, wall time) to runs/bench/<name>.json."""
    from spom.atomic import atomic_write_json

    width = max(len(k) for k, _ in rows)
    print(f"\n{name}{' (--quick)' if quick else ''}")
    print("-" * (width + 16))
    for k, v in rows:
        v = f"{v:,.4g}" if isinstance(v, float) else str(v)
        print(f"{k:<{width}}  {v:>12}")
    m = machine()
    wall = time.perf_counter() - started
    print(f"(load average {m['loadavg_1_5_15']}, {m['cpus']} CPUs, torch threads {m['torch_threads']}, "
          f"fp32 matmul {m['matmul_gflops_at_end']:.0f} GFLOP/s, wall {wall:.0f} s)")
    path = OUT_DIR / f"{name}{'_quick' if quick else ''}.json"
    atomic_write_json(path, {"benchmark": name, "quick": quick, "wall_s": round(wall, 1),
                             "machine": m, **data})
    print(f"wrote {path.relative_to(ROOT)}")
    return path


def photo_like(rng: np.random.Generator, size: int = 224) -> np.ndarray:
    """A smooth RGB uint8 image with mild noise: JPEG-compresses and decodes like a photo
    (pure noise would make files, and their decoding, unrealistically heavy)."""
    from PIL import Image

    low = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
    img = np.asarray(Image.fromarray(low).resize((size, size), Image.BICUBIC), dtype=np.int16)
    img = img + rng.integers(-12, 13, img.shape, dtype=np.int16)
    return np.clip(img, 0, 255).astype(np.uint8)


TASKS = {"drawer-open": ["open the drawer", "pull the drawer open"],
         "drawer-close": ["close the drawer", "push the drawer shut"]}


def synthetic_dataset(root, counts: dict[str, int], size: int = 224, seed: int = 0) -> Path:
    """An SP-RT-1-layout dataset (same rule as tests/conftest.py: a success turns the after
    image's top half white), but with photo-like size×size JPEGs, closer to real inputs."""
    from spom.data.layout import DatasetWriter

    rng = np.random.default_rng(seed)
    n = 0
    with DatasetWriter(root) as w:  # info.json is complete once the writer is closed
        for split, k in counts.items():
            for i in range(k):
                task = list(TASKS)[i % 2]
                success = i % 3 != 0
                before = photo_like(rng, size)
                after = before.copy()
                if success:
                    after[: size // 2] = 255
                w.write(f"episode{n}", split, TASKS[task][(i // 2) % 2], before, after, success,
                        {"task": task, "source": "bench-synthetic"})
                n += 1
    return Path(root)
