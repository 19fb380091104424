"""`spom bench` end to end on the synthetic dataset (a success turns the after image's top half
white: learnable) with a tiny preset and two seeds: the table files agree with the cell files,
a rerun trains nothing, judge rows run against a loopback server and are "not run" without one,
and the paired statistics hold what they promise."""

import csv
import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from conftest import preset_file, run, tiny_preset, write_synthetic
from fake_api import FakeAPI
from spom.bench.stats import paired, paired_bootstrap_ci
from spom.metrics import seed_test

API_ENV = ("OPENAI_API_KEY", "OPENAI_BASE_URL", "GEMINI_API_KEY", "GOOGLE_API_KEY", "GEMINI_BASE_URL")


def table_toml(url: str) -> str:
    return f'''title = "test table"

[[row]]
name = "λ-Repformer"

[[row]]
name = "instruction only"
variant = "instruction_only"

[[row]]
name = "majority"
baseline = "majority"

[[row]]
name = "xiao"
baseline = "xiao"

[[row]]
name = "GPT-4V offline"
baseline = "judge:openai:gpt-4o"

[[row]]
name = "GPT-4V loopback"
baseline = "judge:openai:loopback-vlm"  # another model: its cached answers are not gpt-4o's
base_url = "{url}"
'''


def sees_success(req) -> bool:
    from test_judges import sees_success as perfect

    return perfect(req)


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """The table run once (a loopback server answering like a perfect model), then rerun."""
    root = tmp_path_factory.mktemp("bench")
    data = write_synthetic(root / "data", counts=(("train", 48), ("valid", 16), ("test", 24)))
    preset = preset_file(root, dataclasses.replace(tiny_preset(epochs=4), name="tiny"))
    out = root / "out"
    with pytest.MonkeyPatch.context() as mp, FakeAPI() as api:
        for name in API_ENV:  # no developer key may leak in: the offline judge must stay offline
            mp.delenv(name, raising=False)
        api.answers = lambda req: "True" if sees_success(req) else "False"
        table = root / "table.toml"
        table.write_text(table_toml(api.url))
        argv = ["bench", table, "--data", data, "--seeds", 2, "--out", out, "--cache", root / "cache",
                "--preset", preset]
        yield {"root": root, "data": data, "out": out, "argv": argv, "api": api, "preset": preset}


@pytest.fixture(scope="module")
def first(bench):
    from spom.cli import main

    code = main([str(a) for a in bench["argv"]])
    assert code == 0
    return json.loads((bench["out"] / "table.json").read_text())


def rows(summary):
    return {r["name"]: r for r in summary["rows"]}


def test_table_files_agree_with_the_cell_files(bench, first):
    out = bench["out"]
    for f in ("table.md", "table.csv", "table.json", "table.png"):
        assert (out / f).is_file()
    assert (out / "table.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "table.md").read_text()
    with open(out / "table.csv") as f:
        by_name = {r["row"]: r for r in csv.DictReader(f)}
    ran = [r for r in first["rows"] if r["status"] == "ok"]
    assert {r["name"] for r in ran} == {"λ-Repformer", "instruction only", "majority", "xiao", "GPT-4V loopback"}
    for r in ran:
        cells = [json.loads((out / c).read_text()) for c in r["cells"]]
        assert [c["seed"] for c in cells] == [0, 1]
        accs = [float(np.mean(c["correct"])) for c in cells]
        assert r["accuracy"]["values"] == pytest.approx(accs)
        assert float(by_name[r["name"]]["accuracy_mean"]) == pytest.approx(np.mean(accs), abs=1e-6)
        assert f"| {r['name']} | {100 * np.mean(accs):.2f} ± {100 * np.std(accs, ddof=1):.2f} |" in md
        for c in cells:  # the cell keeps every test episode's P(success), and its decision
            assert len(c["p_success"]) == len(c["episodes"]) == c["metrics"]["n"] == 24
            page = (out / "cells" / Path(c["error_sheet"]["html"]).relative_to(out / "cells")).read_text()
            wrong = [i for i, ok in zip(c["episodes"], c["correct"]) if not ok]
            assert c["error_sheet"]["errors"] == len(wrong) and all(i in page for i in c["error_sheet"]["episodes"])
            assert (c["kind"] == "judge") == ("<th>answer</th>" in page)
        assert f"[{r['name']}]({r['error_sheets'][0]})" in md
    lam = rows(first)["λ-Repformer"]
    assert lam["sensitivity_mean_drop"] is not None and "instruction_swap" in lam["per_failure_mode"]
    assert "Accuracy % per failure mode" in md


def test_a_judge_without_a_server_is_not_run_and_says_why(bench, first):
    r = rows(first)["GPT-4V offline"]
    assert r["status"] == "not run" and "OPENAI_API_KEY" in r["reason"]
    assert "accuracy" not in r  # never filled in
    assert f"| GPT-4V offline | not run: {r['reason']}" in (bench["out"] / "table.md").read_text()
    assert not (bench["out"] / "cells" / "GPT-4V-offline").exists()


def test_a_judge_against_the_loopback_server_runs(bench, first):
    r = rows(first)["GPT-4V loopback"]
    assert r["status"] == "ok" and r["accuracy"]["mean"] == 1.0  # the server answers like a perfect model
    assert len(bench["api"].requests) == 24  # one per test episode: the second seed reads the cache


def test_xiao_beats_majority_on_a_learnable_rule(first):
    r = rows(first)
    majority = r["majority"]
    assert majority["accuracy"]["std"] == 0.0 and majority["auroc"]["mean"] == 0.5
    assert r["xiao"]["accuracy"]["mean"] > majority["accuracy"]["mean"]


def test_each_row_is_compared_with_the_best_row(first):
    best = first["best"]
    assert best == max((r for r in first["rows"] if r["status"] == "ok"), key=lambda r: r["accuracy"]["mean"])["name"]
    for r in first["rows"]:
        if r["status"] != "ok":
            continue
        v = r["vs_best"]
        lo, hi = v["bootstrap"]["ci95"]
        assert lo <= v["bootstrap"]["difference"] <= hi
        assert v["bootstrap"]["difference"] == pytest.approx(r["accuracy"]["mean"] - rows(first)[best]["accuracy"]["mean"])
        assert v["mcnemar"]["n"] == 2 * 24  # pooled over the two seeds
        if r["name"] == best:
            assert (lo, hi) == (0.0, 0.0) and v["mcnemar"]["p_value"] == 1.0


def test_a_rerun_trains_nothing(bench, first, capsys):
    cells = sorted((bench["out"] / "cells").rglob("*.json"))
    assert len(cells) == 10
    before = {p: p.stat().st_mtime_ns for p in cells}
    asked = len(bench["api"].requests)
    code, out, err = run(capsys, *bench["argv"])
    assert code == 0, err
    assert {p: p.stat().st_mtime_ns for p in cells} == before
    assert out.count("cached") == 10 and "epoch" not in out
    assert len(bench["api"].requests) == asked
    assert json.loads((bench["out"] / "table.json").read_text())["rows"] == first["rows"]


def test_paired_bootstrap_ci():
    rng = np.random.default_rng(1)
    a = rng.random((3, 50)) < 0.8
    b = rng.random((3, 50)) < 0.6
    ci = paired_bootstrap_ci(a, b)
    assert ci["ci95"][0] <= ci["difference"] <= ci["ci95"][1]
    assert ci["difference"] == pytest.approx(a.mean() - b.mean())
    assert paired_bootstrap_ci(a, a)["ci95"] == [0.0, 0.0]
    assert paired_bootstrap_ci(a, b) == ci  # a fixed seed: the same interval every time


def test_seed_test_asks_whether_recipes_differ_not_models():
    """Two runs of one recipe whose seeds spread: McNemar on the pooled pairs calls them
    different, Welch's test over the seeds does not; a gap many times the spread it does find."""
    from scipy.stats import ttest_ind

    rng = np.random.default_rng(0)

    def run(levels):  # seeds × 400 episodes, each seed right on its own share of them
        return np.stack([rng.random(400) < p for p in levels])

    a, b = run([0.50, 0.62, 0.74]), run([0.52, 0.66, 0.78])  # one recipe: seed-to-seed spread
    far, tight = run([0.90, 0.91, 0.92]), run([0.70, 0.71, 0.72])
    assert paired(b, a)["mcnemar"]["p_value"] < 0.05  # the models differ...
    same = seed_test(b, a)
    assert same["welch_p_value"] > 0.5  # ...the recipe does not
    assert same["difference"] == pytest.approx(b.mean() - a.mean())
    assert same["welch_p_value"] == pytest.approx(ttest_ind(b.mean(1), a.mean(1), equal_var=False).pvalue)
    assert seed_test(far, tight)["welch_p_value"] < 0.01
    assert seed_test(far[:1], a[:1])["welch_p_value"] is None  # one seed a side: no test
    assert paired(b, a)["seeds"] == same


def test_the_slots_table_says_what_the_preset_lacks(bench, capsys, tmp_path):
    code, out, err = run(capsys, "bench", "slots", "--data", bench["data"], "--seeds", 1, "--out", tmp_path / "o",
                         "--cache", bench["root"] / "cache", "--preset", bench["preset"])
    assert code == 0, err
    r = rows(json.loads((tmp_path / "o" / "table.json").read_text()))
    assert r["SR only"]["status"] == "ok"
    for name in ("SR+AR+NR", "SR+AR", "AR only", "AR+NR"):
        assert r[name]["status"] == "not run" and "no AR source" in r[name]["reason"]
    assert "narratives" in r["SR+NR"]["reason"] and "narratives" in r["NR only"]["reason"]
    assert "SR+AR: not run: not available in this preset" in out


@pytest.mark.parametrize("text, names", [
    ('[[row]]\nname = "a"\nvariant = "nope"\n', "'variant'"),
    ('[[row]]\nname = "a"\nbaseline = "majority"\nslots = ["sr"]\n', "'slots'"),
    ('[[row]\nname = "a"\n', "invalid TOML"),
    ('[[row]]\nbaseline = "xiao"\n', "'name'"),
    ('[[row]]\nname = "a"\nbaseline = "judge:nope:m"\n', "'baseline'"),
    ('[[row]]\nname = "a"\nset = ["decoder.nope=1"]\n', "decoder.nope"),
])
def test_a_malformed_table_is_one_line_naming_the_file_and_field(bench, capsys, tmp_path, text, names):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    code, out, err = run(capsys, "bench", path, "--data", bench["data"], "--out", tmp_path / "o")
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and str(path) in err and names in err
    assert not (tmp_path / "o").exists()


def test_the_built_in_tables_load_and_sr_backbones_follows_the_preset():
    from spom.bench.runner import expand
    from spom.bench.tables import load_table, table_names

    assert table_names() == ["baselines", "slots", "attention", "unfrozen", "sr-backbones"]
    baselines = [r.name for r in load_table("baselines").rows]
    assert baselines[:8] == ["λ-Repformer", "instruction+after", "instruction only", "majority class",
                             "Xiao et al. style", "UNITER-style, 4 layers", "UNITER-style base", "UNITER-style large"]
    sr = [r.name for r in expand(load_table("sr-backbones"), "offline").rows]
    assert sr == ["SR = efficientnet-lite0-stage3:pooled", "SR = efficientnet-lite0-stage3:grid", "SR = all of them"]


def test_the_output_is_never_written_into_the_dataset(bench, capsys):
    code, out, err = run(capsys, "bench", "baselines", "--data", bench["data"], "--out", bench["data"] / "bench")
    assert code == 2 and "inside the input folder" in err


def test_uniter_rows_run_where_they_fit_and_say_why_not_where_they_do_not(bench, capsys, tmp_path):
    table = tmp_path / "uniter.toml"
    table.write_text('[[row]]\nname = "UNITER tiny"\nvariant = "single_stream"\nset = ["decoder.enc_layers=2"]\n\n'
                     '[[row]]\nname = "UNITER base"\nmodel = "uniter-base"\n')
    code, out, err = run(capsys, "bench", table, "--data", bench["data"], "--seeds", 1, "--out", tmp_path / "o",
                         "--cache", bench["root"] / "cache", "--preset", bench["preset"], "--max-cell-minutes", 1)
    assert code == 0, err
    r = rows(json.loads((tmp_path / "o" / "table.json").read_text()))
    assert r["UNITER tiny"]["status"] == "ok"
    cell = json.loads((tmp_path / "o" / r["UNITER tiny"]["cells"][0]).read_text())
    assert cell["extra"]["decoder_weights"] == "trained from scratch" and cell["extra"]["projected_train_s"] < 60
    slow = r["UNITER base"]
    assert slow["status"] == "not run" and "--max-cell-minutes 1" in slow["reason"]
    assert re.search(r"would train (at least|about) \d", slow["reason"])  # a lower bound where one small step says enough
    assert f"UNITER base: not run: {slow['reason']}" in out
