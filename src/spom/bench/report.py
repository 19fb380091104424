"""A bench table's summary (per row over seeds, and each row against the best) and its files:
OUT/table.json, table.md, table.csv and table.png (accuracy bars with ± std error bars)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from spom.atomic import atomic_write_bytes, atomic_write_json
from spom.bench.stats import paired
from spom.bench.tables import Table
from spom.errors import SpomError
from spom.metrics import format_mean_std, format_p, mean_std
from spom.model.repformer import FROM_SCRATCH


def _ms(values):
    vals = [v for v in values if v is not None]
    return mean_std(vals) if vals and len(vals) == len(values) else None


def summarise(table: Table, results: dict, seeds: list[int]) -> dict:
    rows = []
    for name, entry in results.items():
        row = entry["row"]
        out = {"name": name, "kind": row.kind, "spec": row.spec()}
        if "not_run" in entry:
            rows.append({**out, "status": "not run", "reason": entry["not_run"]})
            continue
        cells = entry["cells"]
        m = [c["metrics"] for c in cells]
        sens = [x["instruction_sensitivity"] or {} for x in m]
        modes = sorted({k for x in m for k in x["per_failure_mode"]})
        out.update(status="ok", seeds=[c["seed"] for c in cells], n=m[0]["n"],
                   accuracy=_ms([x["accuracy"] for x in m]), auroc=_ms([x["auroc"] for x in m]),
                   ece=_ms([x["ece"] for x in m]), swap_accuracy=_ms([x["swap_accuracy"] for x in m]),
                   sensitivity_mean_drop=_ms([s.get("mean_drop") for s in sens]),
                   sensitivity_flip_rate=_ms([s.get("flip_rate") for s in sens]),
                   per_failure_mode={k: _ms([x["per_failure_mode"].get(k) for x in m]) for k in modes},
                   cells=[str(Path("cells") / row.slug / f"seed{c['seed']}.json") for c in cells],
                   error_sheets=[str(Path("cells") / row.slug / Path(c["error_sheet"]["html"]).name) for c in cells])
        if "decoder_weights" in cells[0].get("extra", {}):
            out["decoder_weights"] = cells[0]["extra"]["decoder_weights"]
        if not out["sensitivity_mean_drop"] and sens[0].get("reason"):
            out["sensitivity_reason"] = sens[0]["reason"]
        rows.append(out)
    ran = [r for r in rows if r["status"] == "ok"]
    best = max(ran, key=lambda r: r["accuracy"]["mean"])["name"] if ran else None
    if best is not None:
        by_seed = {name: {c["seed"]: c for c in e.get("cells", [])} for name, e in results.items()}
        ref = by_seed[best]
        for r in ran:
            common = [s for s in seeds if s in ref and s in by_seed[r["name"]]]
            if any(ref[s]["episodes"] != by_seed[r["name"]][s]["episodes"] for s in common):
                raise SpomError(f"bench: rows {best!r} and {r['name']!r} were scored on different test episodes")
            a = np.array([ref[s]["correct"] for s in common], dtype=bool)
            b = np.array([by_seed[r["name"]][s]["correct"] for s in common], dtype=bool)
            r["vs_best"] = {"best": best, "seeds": common, **paired(b, a)}  # this row − the best
    return {"table": table.name, "title": table.title, "seeds": list(seeds), "best": best, "rows": rows}


def _pct(ms) -> str:
    return "–" if ms is None else format_mean_std(ms)


def _raw(ms) -> str:
    return "–" if ms is None else f"{ms['mean']:.3f} ± {ms['std']:.3f}"


def _vs(r) -> tuple[str, str, str]:
    v = r.get("vs_best")
    if v is None or r["name"] == v["best"]:
        return ("best row", "", "") if v is not None else ("", "", "")
    lo, hi = v["bootstrap"]["ci95"]
    return (f"{100 * v['bootstrap']['difference']:+.2f} [{100 * lo:+.2f}, {100 * hi:+.2f}]",
            f"{v['mcnemar']['p_value']:.3g}", format_p(v["seeds"]["welch_p_value"]))


COLUMNS = ["row", "accuracy %", "AUROC", "ECE", "swap accuracy %", "sensitivity drop", "flip rate %",
           "Δ acc vs best % [95% CI]", "McNemar p", "Welch p over seeds"]


def _cells(r) -> list[str]:
    if r["status"] != "ok":
        return [r["name"], f"not run: {r['reason']}"] + [""] * (len(COLUMNS) - 2)
    return [r["name"], _pct(r["accuracy"]), _raw(r["auroc"]), _raw(r["ece"]), _pct(r["swap_accuracy"]),
            _raw(r["sensitivity_mean_drop"]), _pct(r["sensitivity_flip_rate"]), *_vs(r)]


def markdown(summary: dict) -> str:
    lines = [f"# {summary['title'] or summary['table']}", "",
             f"Seeds {summary['seeds']}; mean ± std over seeds; Δ: this row − the best row "
             f"({summary['best']}), paired bootstrap over test episodes; McNemar pooled over seeds (both: these models); "
             f"Welch's t-test over the seeds' accuracies (these recipes).", "",
             "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in _cells(r)) + " |" for r in summary["rows"]]
    ran = [r for r in summary["rows"] if r["status"] == "ok"]
    pretrained = [r for r in ran if r.get("decoder_weights", FROM_SCRATCH) != FROM_SCRATCH]
    if any("decoder_weights" in r for r in ran):
        lines += ["", "Model rows' decoders were trained from scratch on the frozen features"
                  + (", except: " + "; ".join(f"{r['name']}: {r['decoder_weights']}" for r in pretrained)
                     if pretrained else " (none started from pretrained decoder weights).")]
    if ran:
        lines += ["", "Hardest errors (before / after, instruction, label, P(success)) of each row's first seed: "
                  + ", ".join(f"[{r['name']}]({r['error_sheets'][0]})" for r in ran) + "."]
    modes = sorted({k for r in summary["rows"] if r["status"] == "ok" for k in r["per_failure_mode"]})
    if modes:
        lines += ["", "Accuracy % per failure mode:", "", "| row | " + " | ".join(modes) + " |",
                  "|" + "---|" * (len(modes) + 1)]
        lines += ["| " + r["name"] + " | " + " | ".join(_pct(r["per_failure_mode"].get(k)) for k in modes) + " |"
                  for r in summary["rows"] if r["status"] == "ok"]
    return "\n".join(lines) + "\n"


def csv_text(summary: dict) -> str:
    modes = sorted({k for r in summary["rows"] if r["status"] == "ok" for k in r["per_failure_mode"]})
    fields = ["row", "status", "reason", "seeds", "accuracy_mean", "accuracy_std", "auroc_mean", "auroc_std",
              "ece_mean", "ece_std", "swap_accuracy_mean", "sensitivity_mean_drop", "sensitivity_flip_rate",
              "diff_vs_best", "diff_ci95_lo", "diff_ci95_hi", "mcnemar_p"] + [f"acc_{m}" for m in modes]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(fields)

    def mean(ms, key="mean"):
        return "" if ms is None else f"{ms[key]:.6f}"

    for r in summary["rows"]:
        if r["status"] != "ok":
            w.writerow([r["name"], r["status"], r["reason"]] + [""] * (len(fields) - 3))
            continue
        v = r.get("vs_best")
        w.writerow([r["name"], "ok", "", " ".join(map(str, r["seeds"])), mean(r["accuracy"]),
                    mean(r["accuracy"], "std"), mean(r["auroc"]), mean(r["auroc"], "std"), mean(r["ece"]),
                    mean(r["ece"], "std"), mean(r["swap_accuracy"]), mean(r["sensitivity_mean_drop"]),
                    mean(r["sensitivity_flip_rate"]),
                    *(["", "", "", ""] if v is None else
                      [f"{v['bootstrap']['difference']:.6f}", f"{v['bootstrap']['ci95'][0]:.6f}",
                       f"{v['bootstrap']['ci95'][1]:.6f}", f"{v['mcnemar']['p_value']:.6g}"]),
                    *[mean(r["per_failure_mode"].get(m)) for m in modes]])
    return buf.getvalue()


def figure(summary: dict):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = summary["rows"]
    fig = Figure(figsize=(max(5.0, 1.1 * len(rows) + 1), 4.5))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    x = np.arange(len(rows))
    ran = [r["status"] == "ok" for r in rows]
    means = [100 * r["accuracy"]["mean"] if ok else 0.0 for r, ok in zip(rows, ran)]
    stds = [100 * r["accuracy"]["std"] if ok else 0.0 for r, ok in zip(rows, ran)]
    ax.bar(x, means, yerr=stds, capsize=4, color=["tab:orange" if r["name"] == summary["best"] else "tab:blue"
                                                  for r in rows], edgecolor="black")
    for i, ok in enumerate(ran):
        if not ok:  # an empty slot says so; never a bar of zero height that reads as 0 %
            ax.text(i, 2, "not run", rotation=90, ha="center", va="bottom", color="gray")
    ax.set_xticks(x, [r["name"] for r in rows], rotation=30, ha="right")
    ax.set_ylim(0, 100)
    ax.set_ylabel("test accuracy % (mean ± std over seeds)")
    ax.set_title(summary["title"] or summary["table"])
    fig.tight_layout()
    return fig


def write_outputs(summary: dict, out) -> list[Path]:
    from spom.metrics import png_bytes

    out = Path(out)
    png = png_bytes(figure(summary))  # drawn before any file is written
    paths = [out / "table.json", out / "table.md", out / "table.csv", out / "table.png"]
    atomic_write_json(paths[0], summary)
    atomic_write_bytes(paths[1], markdown(summary).encode())
    atomic_write_bytes(paths[2], csv_text(summary).encode())
    atomic_write_bytes(paths[3], png)
    return paths
