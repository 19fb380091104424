"""API narration throughput: spom's narrator client + narrative cache against a local server.

The server is the tests' fake OpenAI-compatible one (tests/fake_api.py) on 127.0.0.1, answering
each chat request after a fixed delay that stands in for a remote model's latency. Measured on
224×224 JPEGs (photo-like), each figure a median over repeats with a fresh cache:
    overhead   ms per image at zero server delay, one worker (client, base64, JSON, cache write)
    workers    images/s at 50 ms per answer with 1, 4 and 8 parallel calls (`--workers`)
    cached     images/s of a second pass that finds every narrative in the cache

    python benchmarks/bench_narrators.py [--quick]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from _common import ROOT, median, parse_args, photo_like, report, timed

sys.path.insert(0, str(ROOT / "tests"))
from fake_api import FakeAPI, Rule  # noqa: E402

DELAY_S = 0.05


def main() -> None:
    args = parse_args(__doc__.splitlines()[0])
    started = time.perf_counter()
    from spom.apiclient import RetryPolicy
    from spom.narration import create_narrator
    from spom.narration.cache import NarrativeCache, narrate_images

    n_images = 8 if args.quick else 64
    repeats = 1 if args.quick else 3
    tmp = Path(tempfile.mkdtemp(prefix="bench-narr-"))
    rng = np.random.default_rng(0)
    images = []
    for i in range(n_images):
        p = tmp / f"{i}.jpg"
        Image.fromarray(photo_like(rng)).save(p, quality=90)
        images.append(p)
    instructions = ["open the drawer"] * n_images
    data: dict = {"images": n_images, "delay_s": DELAY_S, "raw": {}}
    rows = []
    with FakeAPI() as api:
        narrator = create_narrator("openai:bench-vlm", base_url=api.url, policy=RetryPolicy())

        def run(workers: int, cache_dir: Path) -> float:
            s, done = timed(narrate_images, narrator, images, instructions, NarrativeCache(cache_dir),
                            workers=workers, progress=False)
            assert done.counts["failed"] == 0
            return s

        zero = [run(1, tmp / f"c0-{r}") for r in range(repeats)]
        data["raw"]["zero_delay_s"] = zero
        rows.append(("overhead, ms/image (no server delay)", median(zero) / n_images * 1e3))
        api.script.append(Rule("sleep", times=-1, sleep=DELAY_S))
        for workers in (1, 4, 8):
            ts = [run(workers, tmp / f"c{workers}-{r}") for r in range(repeats)]
            data["raw"][f"workers{workers}_s"] = ts
            rows.append((f"{DELAY_S * 1e3:.0f} ms server, {workers} worker(s), images/s", n_images / median(ts)))
        cached = [run(8, tmp / "c8-0") for _ in range(repeats)]
        data["raw"]["cached_s"] = cached
        rows.append(("all cached, images/s", n_images / median(cached)))
        rows.append(("noise: max/min of the 4-worker repeats",
                     max(data["raw"]["workers4_s"]) / min(data["raw"]["workers4_s"])))
    data["figures"] = dict(rows)
    report("narrators", rows, data, started, args.quick)


if __name__ == "__main__":
    main()
