"""`spom bench`: every row of a table (the paper's baselines and ablations, or a TOML file) over
seeds on the dataset's fixed splits; resumable; Markdown, CSV, JSON and a PNG (docs/bench.md)."""

from __future__ import annotations

from pathlib import Path

from spom.cli.common import at_least, cache_dir, dataset_args, read_data, refuse_overwriting_inputs, runtime_args


def register(sub) -> None:
    be = sub.add_parser("bench", help="run a table of models and baselines over seeds (the paper's tables); "
                        "resumable")
    be.add_argument("table", metavar="TABLE", help="a built-in table (baselines, slots, attention, sr-backbones, "
                    "unfrozen) or a TOML table file (docs/bench.md)")
    dataset_args(be)
    be.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 per row (default: %(default)s)")
    be.add_argument("--out", default=None, help="output folder: cells/<row>/seed<k>.json (kept on rerun), "
                    "table.md, table.csv, table.json, table.png (default: runs/bench/<TABLE>)")
    be.add_argument("--preset", default="offline", help="the preset of model rows that name none: a built-in "
                    "preset or a .toml file (default: %(default)s)")
    be.add_argument("--max-cell-minutes", type=float, default=60.0,
                    help="a model row whose training is projected (one step timed) to take longer a seed is not run, "
                         "with the projection; 0: no limit (default: %(default)s)")
    runtime_args(be)
    be.set_defaults(func=run)


def run(a) -> None:
    from spom.bench.report import summarise, write_outputs
    from spom.bench.runner import Bench, expand, run_table
    from spom.bench.tables import load_table
    from spom.device import resolve_device
    from spom.errors import SpomError
    from spom.metrics import format_mean_std

    at_least("--seeds", a.seeds, 1)
    if not a.max_cell_minutes >= 0:  # NaN too
        raise SpomError(f"--max-cell-minutes must be at least 0 (got {a.max_cell_minutes})")
    table = load_table(a.table)
    out = Path(a.out) if a.out else Path("runs") / "bench" / table.name
    if out.exists() and not out.is_dir():
        raise SpomError(f"--out {out}: is a file; give a folder")
    inputs = [a.data] + [p for p in (a.table, a.preset) if Path(p).is_file()]
    refuse_overwriting_inputs({"--out": [out]}, inputs)
    device = resolve_device(a.device)
    table = expand(table, a.preset)
    ds = read_data(a)
    bench = Bench(ds, out, Path(cache_dir(a)), a.preset, device, a.precision, max_cell_minutes=a.max_cell_minutes)
    seeds = list(range(a.seeds))
    summary = summarise(table, run_table(bench, table, seeds), seeds)
    files = write_outputs(summary, out)
    for r in summary["rows"]:
        if r["status"] == "ok":
            print(f"{r['name']}: accuracy {format_mean_std(r['accuracy'])} over {len(r['seeds'])} seed(s)")
        else:
            print(f"{r['name']}: not run: {r['reason']}")
    print("wrote " + ", ".join(str(f) for f in files))
