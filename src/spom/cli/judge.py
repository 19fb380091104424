"""`spom judge`: an MLLM judge (the paper's GPT-4V / Gemini / InstructBLIP baselines) on a dataset
split, the `spom eval` report with the judge's answers (spom.baselines, docs/baselines.md)."""

from __future__ import annotations

import sys

from spom.cli.common import (at_least, cache_dir, dataset_args, output_file, read_data, refuse_overwriting_inputs,
                             runtime_args)
from spom.errors import SpomError


def register(sub) -> None:
    ju = sub.add_parser("judge", help="ask a multimodal LLM (zero- or few-shot, the paper's prompts) whether "
                        "each episode succeeded; report as spom eval")
    dataset_args(ju)
    ju.add_argument("--judge", required=True, help="openai:<model> (any OpenAI-compatible server) | "
                    "gemini:<model> | hf:<model id or folder> (a local vision-language model)")
    ju.add_argument("--split", default="test", help="split to judge (default: %(default)s)")
    ju.add_argument("--report", required=True, help="JSON report path (PNGs are written next to it)")
    ju.add_argument("--style", default=None, help="the paper's prompt and images: gpt4v, gemini (two images) or "
                    "instructblip (before | after as one image) (default: gpt4v for openai:, gemini for gemini:, "
                    "instructblip for hf:)")
    ju.add_argument("--shots", type=int, default=0, help="0 (zero-shot) or 6: three successful and three failed "
                    "training episodes shown first (default: %(default)s)")
    ju.add_argument("--seed", type=int, default=0, help="draws the few-shot examples (default: %(default)s)")
    ju.add_argument("--shots-data", default=None, metavar="DIR",
                    help="dataset whose train split gives the few-shot examples (default: --data; an SP-HSR "
                         "dataset has no train split)")
    ju.add_argument("--base-url", default=None, help="API server (default: $OPENAI_BASE_URL / $GEMINI_BASE_URL, "
                    "else the official one), e.g. http://localhost:8000/v1 for vLLM")
    ju.add_argument("--api-key-env", default=None,
                    help="environment variable holding the key (default OPENAI_API_KEY; GEMINI_API_KEY or GOOGLE_API_KEY)")
    ju.add_argument("--no-logprobs", action="store_true",
                    help="do not ask for log-probabilities (AUROC then comes from the hard answers)")
    ju.add_argument("--limit", type=int, default=None, metavar="N", help="judge the split's first N episodes only")
    ju.add_argument("--workers", type=int, default=4, help="parallel API calls (a local model uses one) "
                    "(default: %(default)s)")
    runtime_args(ju, precision=False)  # --device: where a local (hf:) judge runs
    ju.set_defaults(func=run)


def run(a) -> None:
    from spom.baselines.cache import JudgementCache, judgement_cache_dir
    from spom.baselines.judges import Judge, evaluate_judge, judge_report, save_judge_report
    from spom.device import resolve_device

    at_least("--workers", a.workers, 1)
    if a.limit is not None:
        at_least("--limit", a.limit, 1)
    path = output_file("--report", a.report)
    pngs = [path.with_name(f"{path.stem}_{kind}.png") for kind in ("confusion", "reliability")]  # as write_report
    refuse_overwriting_inputs({"--report": [path, *pngs]}, [a.data, *([a.shots_data] if a.shots_data else [])])
    judge = Judge.create(a.judge, style=a.style, shots=a.shots, seed=a.seed, base_url=a.base_url,
                         api_key_env=a.api_key_env, logprobs=not a.no_logprobs,
                         device=resolve_device(a.device) if a.judge.startswith("hf:") else None)
    ds = read_data(a)
    episodes = ds.split(a.split)[:a.limit]
    if not episodes:
        raise SpomError(f"{a.data}: split '{a.split}' holds no valid episodes")
    unlabelled = [e.id for e in episodes if e.label is None]
    if unlabelled:
        raise SpomError(f"{a.data}: episode {unlabelled[0]} has no label ('succeeded' is null); a judge is "
                        "scored against labels")
    train = None
    if a.shots:
        source = a.shots_data or a.data
        shots_ds = ds if source == a.data else _read(source, a.strict)
        if "train" not in shots_ds.splits:
            raise SpomError(f"--shots {a.shots}: the examples come from a train split and {source} has none "
                            f"(found: {', '.join(shots_ds.splits) or 'none'}); give --shots-data DIR")
        if shots_ds is ds and a.split == "train":
            raise SpomError("--shots with --split train: the examples would be drawn from the episodes judged; "
                            "judge another split")
        train = shots_ds.split("train")
    cache = JudgementCache(judgement_cache_dir(cache_dir(a)))
    result = evaluate_judge(judge, episodes, train, cache, workers=a.workers)
    report = judge_report(result, {"data": str(a.data), "split": a.split})
    files = save_judge_report(report, path, result)
    reasons = sorted({r for r in result.errors if r})
    for r in reasons[:5]:
        print(f"judge call failed: {r}", file=sys.stderr)
    c = result.counts
    print(f"accuracy {report['accuracy']:.4f} (abstentions count as wrong; answered only: "
          f"{_fmt(report['accuracy_answered'])}), auroc {_fmt(report['auroc'])}, ece {report['ece']:.4f}, "
          f"n {report['n']}")
    print(f"abstentions {report['unparseable']} ({report['abstention_rate']:.1%}: {report['abstentions']['refusal']} "
          f"refusals, {report['abstentions']['unparseable']} unparseable, {report['abstentions']['error']} failed calls); "
          f"AUROC from {report['auroc_from']}")
    print(f"{c['asked']} asked, {c['cached']} cached, {c['failed']} failed ({judge.id}, style {judge.style.name}, "
          f"{judge.shots}-shot)")
    print("wrote " + ", ".join(str(f) for f in files))


def _read(root, strict: bool):
    from spom.data.layout import read_dataset

    return read_dataset(root, strict=strict)


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.4f}"
