"""`spom serve` under load: K concurrent clients, with and without micro-batching, and RSS growth.

A checkpoint from train_run (offline preset, 1 epoch, small synthetic dataset); the real server
in a subprocess on 127.0.0.1 (`spom serve`), spoken to by spom.client.Client threads sending
224x224 JPEG pairs (as a robot camera gives them) to POST /v1/predict.
    load        K = 1, 4, 8, 16 clients, each sending requests back to back for --seconds:
                requests/s, p50 / p99 latency, errors (must be 0). Once with micro-batching
                (the default: a forward takes up to 16 pairs queued while the last one ran) and
                once without (--max-batch 1), each server started fresh, the two interleaved
                K by K.
    memory      the server's RSS after a warm-up, then after N more requests (default 10,000: a
                mix of pair predictions, stream frames and rejected bad requests), with 4
                clients: the growth.
The last lines: each K's throughput with and without batching, errors, the RSS growth.

    python benchmarks/bench_serve.py [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
from PIL import Image

from _common import median, percentile, photo_like, report, synthetic_dataset

CLIENTS = (1, 4, 8, 16)


def jpeg(rgb) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(checkpoint: Path, *extra) -> tuple[subprocess.Popen, str]:
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "spom.cli", "--quiet", "serve", "--checkpoint", str(checkpoint),
                             "--port", str(port), "--device", "cpu", "--max-in-flight", "256", *map(str, extra)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            urllib.request.urlopen(url + "/healthz", timeout=1).read()
            return proc, url
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise SystemExit("the server did not start")


def stop(proc) -> None:
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def load(url: str, k: int, seconds: float, pairs: list) -> dict:
    """k client threads, each sending predictions back to back until the time is up."""
    from spom.client import Client

    latencies, errors, stop_at = [], [0], time.perf_counter() + seconds
    lock = threading.Lock()

    def client(i):
        c = Client(url, attempts=1)
        j = i
        while time.perf_counter() < stop_at:
            instruction, before, after = pairs[j % len(pairs)]
            t = time.perf_counter()
            try:
                c.predict(instruction, before, after)
                with lock:
                    latencies.append(time.perf_counter() - t)
            except Exception:
                with lock:
                    errors[0] += 1
            j += k

    started = time.perf_counter()
    threads = [threading.Thread(target=client, args=(i,)) for i in range(k)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - started
    return {"clients": k, "requests": len(latencies), "rps": len(latencies) / wall, "errors": errors[0],
            "p50_ms": median(latencies) * 1e3, "p99_ms": percentile(latencies, 99) * 1e3}


def mixed_requests(url: str, n: int, pairs: list, k: int = 4) -> int:
    """n requests from k threads: 2 of 5 pair predictions, 2 of 5 stream frames, 1 of 5 a bad
    request (malformed JSON, a corrupt image) that the server rejects. Returns unexpected replies."""
    from spom.client import Client

    unexpected, lock = [0], threading.Lock()
    bad_bodies = [b"{not json", json.dumps({"instruction": "open", "before": "QUJD", "after": "QUJD"}).encode()]

    def worker(i):
        c = Client(url, attempts=1)
        stream = c.stream(pairs[i][0], pairs[i][1])
        for j in range(i, n, k):
            instruction, before, after = pairs[j % len(pairs)]
            try:
                kind = j % 5
                if kind < 2:
                    c.predict(instruction, before, after)
                elif kind < 4:
                    stream.push(after)
                    if len(stream) >= 50:  # a sub-task ends; the next one opens a stream
                        stream.close()
                        stream = c.stream(instruction, before)
                else:
                    req = urllib.request.Request(url + "/v1/predict", data=bad_bodies[j % 2], method="POST",
                                                 headers={"Content-Type": "application/json"})
                    try:
                        urllib.request.urlopen(req, timeout=30).read()
                        raise AssertionError("a bad request was accepted")
                    except urllib.error.HTTPError as e:
                        if e.code not in (400, 422):
                            raise
            except Exception:
                with lock:
                    unexpected[0] += 1
        stream.close()

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(k)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return unexpected[0]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes: only checks that the script runs")
    parser.add_argument("--seconds", type=float, default=None, help="per load level (default 20, quick 3)")
    parser.add_argument("--requests", type=int, default=None, help="for the RSS growth (default 10000, quick 300)")
    parser.add_argument("--memory-only", action="store_true", help="only the RSS growth")
    args = parser.parse_args()
    quick = args.quick
    seconds = args.seconds or (3.0 if quick else 20.0)
    n_mixed = args.requests or (300 if quick else 10_000)
    started = time.perf_counter()
    import spom  # noqa: F401  (the package the server runs)
    from spom.data.layout import read_dataset
    from spom.experiment import train_run
    from spom.presets import get_preset

    rng = np.random.default_rng(0)
    images = [jpeg(photo_like(rng)) for _ in range(16)]
    pairs = [("open the drawer" if i % 2 else "close the drawer", images[i], images[(i + 1) % 16]) for i in range(16)]

    with tempfile.TemporaryDirectory(prefix="spom-bench-serve-") as tmp:
        tmp = Path(tmp)
        ds = read_dataset(synthetic_dataset(tmp / "data", {"train": 8, "valid": 4} if quick else {"train": 32, "valid": 16}))
        p = get_preset("offline")
        preset = dataclasses.replace(p, train=dataclasses.replace(p.train, epochs=1))
        train_run(ds, tmp / "run", preset, cache_dir=tmp / "cache", progress=False)
        ckpt = tmp / "run" / "checkpoint"

        results = {"batched": [], "unbatched": []}
        servers = {"batched": ("--max-batch", 16), "unbatched": ("--max-batch", 1)}
        for k in () if args.memory_only else CLIENTS:
            for mode, extra in servers.items():
                proc, url = start(ckpt, *extra)
                load(url, 1, 1.0, pairs)  # warm-up
                results[mode].append(load(url, k, seconds, pairs))
                stop(proc)

        proc, url = start(ckpt)
        unexpected = mixed_requests(url, 200, pairs)  # warm-up: allocator pools, caches
        rss = [rss_mb(proc.pid)]  # after the warm-up, then after each quarter of the requests
        for _ in range(4):
            unexpected += mixed_requests(url, n_mixed // 4, pairs)
            rss.append(rss_mb(proc.pid))
        rss_before, rss_after = rss[0], rss[-1]
        stop(proc)

    rows = []
    for mode in ("batched", "unbatched"):
        for r in results[mode]:
            rows += [(f"{mode}, {r['clients']:>2} clients: requests/s", r["rps"]),
                     (f"{mode}, {r['clients']:>2} clients: p50 / p99 (ms)", f"{r['p50_ms']:.1f} / {r['p99_ms']:.1f}"),
                     (f"{mode}, {r['clients']:>2} clients: errors", r["errors"])]
    rows += [("mixed requests for the RSS figure", n_mixed), ("unexpected replies among them", unexpected),
             ("server RSS after warm-up (MB)", rss_before),
             ("server RSS after each quarter (MB)", " / ".join(f"{r:.0f}" for r in rss[1:]))]
    by = {mode: {r["clients"]: r for r in rs} for mode, rs in results.items()}
    data = {"results": results, "seconds_per_level": seconds, "rss_before_mb": rss_before,
            "rss_after_mb": rss_after, "rss_quarters_mb": rss[1:], "mixed_requests": n_mixed, "unexpected": unexpected,
            "cpu_count": os.cpu_count()}
    report("serve_memory" if args.memory_only else "serve", rows, data, started, quick)
    for k in () if args.memory_only else CLIENTS:
        b, u = by["batched"][k], by["unbatched"][k]
        print(f"{k:>2} clients: batched {b['rps']:.1f} req/s (p50 {b['p50_ms']:.0f} ms, p99 {b['p99_ms']:.0f} ms), "
              f"unbatched {u['rps']:.1f} req/s (p50 {u['p50_ms']:.0f} ms, p99 {u['p99_ms']:.0f} ms); "
              f"batched / unbatched throughput {b['rps'] / u['rps']:.2f}")
    total_errors = sum(r["errors"] for rs in results.values() for r in rs) + unexpected
    print(f"errors: {total_errors}")
    print(f"server RSS growth over {n_mixed:,} requests: {rss_after - rss_before:+.1f} MB "
          f"(by quarter: {', '.join(f'{b - a:+.1f}' for a, b in zip(rss, rss[1:]))} MB)")
    return 1 if total_errors else 0


if __name__ == "__main__":
    sys.exit(main())
