"""MLLM judges: a multimodal LLM asked whether the robot succeeded, with the paper's prompts
(prompts.py), zero-shot or few-shot, over a backend (backends.py); the baseline rows InstructBLIP,
GPT-4V and Gemini of the paper's Table 1 (docs/baselines.md).

    judge = Judge.create("openai:gpt-4o", shots=6)          # style gpt4v, the paper's GPT-4V prompt
    run = evaluate_judge(judge, ds.split("test"), ds.split("train"), JudgementCache(root))
    report = judge_report(run)                               # the `spom eval` report shape, plus the judge's

Scoring: an answer is parsed into success / failure or an abstention (refusal, unparseable, or
no answer: the call failed for good). Accuracy, confusion and the per-task / per-failure-mode
figures count an abstention as wrong; `accuracy_answered` leaves them out and `abstention_rate`
says how many. AUROC, ECE and Brier use P(success): P(true) from the answer's log-probabilities
where the API returned them, else 1 / 0 from the answer, 0.5 for an abstention; `auroc_from` says
which.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from spom.apiclient import ApiError, RetryPolicy, ask_all
from spom.baselines.backends import create_backend
from spom.baselines.cache import JudgementCache
from spom.baselines.conversation import SideBySide, Turn, key_parts
from spom.baselines.parse import Verdict, p_true, parse_answer
from spom.baselines.prompts import DEFAULT_STYLE, EXAMPLE_TEXT, Style, fill, get_style
from spom.data.episode import Episode
from spom.errors import SpomError
from spom.narration.narrator import NarrationError

SHOTS = (0, 6)  # zero-shot, or the paper's three positive and three negative examples
PER_CLASS = 3
THRESHOLD = 0.5


def draw_examples(train: list[Episode], seed: int, per_class: int = PER_CLASS) -> list[Episode]:
    """The few-shot examples: per_class successes and per_class failures of the training episodes,
    drawn at random once with `seed` (so the same for every model), then shuffled together."""
    pos = [e for e in train if e.label is True]
    neg = [e for e in train if e.label is False]
    if len(pos) < per_class or len(neg) < per_class:
        raise SpomError(f"few-shot examples: the train split holds {len(pos)} successes and {len(neg)} failures; "
                        f"{per_class} of each are needed")
    rng = np.random.default_rng(seed)
    picked = [pos[i] for i in rng.choice(len(pos), per_class, replace=False)]
    picked += [neg[i] for i in rng.choice(len(neg), per_class, replace=False)]
    return [picked[i] for i in rng.permutation(len(picked))]


@dataclass
class Judge:
    spec: str  # "openai:gpt-4o"
    backend: object  # backends.OpenAIJudge / GeminiJudge / HFJudge
    style: Style
    shots: int = 0
    seed: int = 0

    @classmethod
    def create(cls, spec: str, style: str | None = None, shots: int = 0, seed: int = 0, base_url: str | None = None,
               api_key_env: str | None = None, policy: RetryPolicy | None = None, logprobs: bool = True,
               device=None) -> "Judge":
        """style: instructblip, gemini or gpt4v (default: the paper's model of the backend's
        family: gpt4v for openai:, gemini for gemini:, instructblip for hf:)."""
        if shots not in SHOTS:
            raise SpomError(f"--shots: 0 (zero-shot) or 6 (three successful and three failed training episodes, "
                            f"as in the paper) (got {shots})")
        backend = create_backend(spec, base_url, api_key_env, policy, logprobs, device)
        st = get_style(style or DEFAULT_STYLE[backend.family])
        if shots and st.few_shot_prompt is None:
            raise SpomError(f"--shots {shots}: the paper ran the {st.name} style zero-shot only "
                            "(its few-shot prompts are gemini's and gpt4v's)")
        if backend.one_image and (not st.side_by_side or shots):
            raise SpomError(f"judge {spec!r}: a local hf: model is shown one image, zero-shot: "
                            "use --style instructblip --shots 0")
        return cls(spec, backend, st, shots, seed)

    @property
    def id(self) -> str:
        """What the answers depend on besides the conversation (the cache key holds that)."""
        return self.backend.id

    def examples(self, train: list[Episode] | None) -> list[Episode]:
        if not self.shots:
            return []
        if not train:
            raise SpomError(f"--shots {self.shots}: no training episodes to draw the examples from")
        return draw_examples(train, self.seed, self.shots // 2)

    def conversation(self, episode: Episode, examples: list[Episode]) -> list[Turn]:
        """Zero-shot: one user turn, the prompt then the image(s). Few-shot: the few-shot prompt
        opens the first example; each example is a user turn (its instruction, before, after)
        and a model turn (its answer word); the query is a last user turn like the examples."""
        s = self.style
        if not examples:
            images = (SideBySide(episode.before, episode.after),) if s.side_by_side else (episode.before, episode.after)
            return [Turn("user", (fill(s.prompt, episode.instruction), *images))]
        turns = []
        for i, ex in enumerate(examples):
            head = (s.few_shot_prompt,) if i == 0 else ()
            turns.append(Turn("user", (*head, fill(EXAMPLE_TEXT, ex.instruction), ex.before, ex.after)))
            turns.append(Turn("model", (s.answers[0] if ex.label else s.answers[1],)))
        turns.append(Turn("user", (fill(EXAMPLE_TEXT, episode.instruction), episode.before, episode.after)))
        return turns

    def describe(self, examples: list[Episode]) -> dict:
        s = self.style
        out = {"backend": self.spec, "id": self.id, "style": s.name, "shots": self.shots,
               "prompt": s.few_shot_prompt if self.shots else s.prompt,
               "images": "before | after side by side, one image" if s.side_by_side else "before, after",
               "logprobs_requested": bool(getattr(self.backend, "logprobs", False))}
        if self.shots:
            out.update(seed=self.seed, example_text=EXAMPLE_TEXT, answers=list(s.answers),
                       examples=[{"episode": e.id, "label": e.label} for e in examples])
        return out


@dataclass
class JudgeRun:
    """One judge over a list of episodes, in their order."""
    episodes: list[Episode]
    verdicts: list[Verdict]
    answers: list[str | None]  # None: no answer came (errors says why)
    errors: list[str | None]
    probs: np.ndarray  # P(success) for AUROC / ECE (see the module's docstring)
    from_logprobs: np.ndarray  # per episode: probs came from log-probabilities
    judge: dict  # Judge.describe
    counts: dict = field(default_factory=dict)  # asked, cached, failed (distinct conversations)

    @property
    def decisions(self) -> list[bool | None]:
        return [v.label for v in self.verdicts]

    @property
    def correct(self) -> np.ndarray:
        """Per episode: the answer was right (an abstention is wrong), for paired comparisons."""
        return np.array([v.label is not None and v.label == e.label for v, e in zip(self.verdicts, self.episodes)])

    def extra(self) -> dict:
        n = len(self.episodes)
        kinds = [v.kind for v in self.verdicts]
        abstentions = {k: kinds.count(k) for k in ("refusal", "unparseable", "error")}
        answered = [i for i, v in enumerate(self.verdicts) if v.answered]
        k = int(self.from_logprobs.sum())
        if answered and k == len(answered):
            source = "P(true) from the answers' log-probabilities (0.5 for abstentions)"
        elif k:
            source = (f"P(true) from log-probabilities for {k} of {len(answered)} answers, hard answers (1/0) for "
                      "the rest, 0.5 for abstentions")
        else:
            why = ("the backend returned no log-probabilities" if self.judge.get("logprobs_requested")
                   else "log-probabilities not asked for")
            source = f"hard answers (1 / 0, 0.5 for abstentions): {why}"
        return {
            "judge": self.judge,
            "unparseable": sum(abstentions.values()),
            "abstentions": abstentions,
            "abstention_rate": (n - len(answered)) / n if n else 0.0,
            "accuracy_answered": float(self.correct[answered].mean()) if answered else None,
            "n_answered": len(answered),
            "auroc_from": source,
            "requests": self.counts,
            "predictions": [{"episode": e.id, "instruction": e.instruction, "label": e.label, "answer": a,
                             "verdict": v.kind, "p_success": float(p), "p_from_logprobs": bool(lp),
                             **({"error": err} if err else {})}
                            for e, a, v, p, lp, err in zip(self.episodes, self.answers, self.verdicts, self.probs,
                                                           self.from_logprobs, self.errors)],
        }


def evaluate_judge(judge: Judge, episodes: list[Episode], train_episodes: list[Episode] | None = None,
                   cache: JudgementCache | None = None, workers: int = 4, progress: bool = True) -> JudgeRun:
    """Ask the judge about every episode; cached answers are not asked again. A call that fails
    for good (retries spent, a malformed reply) is an abstention of kind "error", not cached; a
    fatal API error (bad key, unknown model, server unreachable) stops the run, keeping the
    answers cached so far."""
    from spom.features.cache import image_key

    examples = judge.examples(train_episodes)
    hashes: dict = {}

    def ikey(path) -> str:
        if path not in hashes:
            hashes[path] = image_key(path)
        return hashes[path]

    convs = [judge.conversation(e, examples) for e in episodes]
    keys = [JudgementCache.key(judge.id, key_parts(c, ikey)) for c in convs]
    entries: dict[str, dict] = {}
    errors: dict[str, str] = {}
    todo: dict[str, list[Turn]] = {}
    counts = {"asked": 0, "cached": 0, "failed": 0}
    for key, conv in zip(keys, convs):
        if key in entries or key in todo:
            continue
        hit = cache.get(judge.id, key) if cache is not None else None
        if hit is not None:
            entries[key] = hit
            counts["cached"] += 1
        else:
            todo[key] = conv

    def ask(key: str) -> tuple[str, dict | None, str | None]:
        try:
            r = judge.backend.ask(todo[key])
        except ApiError as e:
            if e.fatal:
                raise
            return key, None, str(e)
        except NarrationError as e:
            return key, None, str(e)
        except RuntimeError as e:  # a local model's failure on this episode (e.g. out of memory)
            return key, None, f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
        return key, {"text": r.text, "refused": r.refused, "logprobs": r.logprobs}, None

    def record(key: str, entry: dict | None, error: str | None) -> None:
        if entry is not None:
            if cache is not None:
                cache.put(judge.id, key, entry)
            entries[key] = entry
            counts["asked"] += 1
        else:
            errors[key] = error
            counts["failed"] += 1
        bar.update(1)
        bar.set_postfix(failed=counts["failed"])

    if todo:
        judge.backend.check()
    bar = tqdm(total=len(todo), desc=f"judge {judge.spec}", unit="episode",
               disable=None if progress and todo else True, leave=False)
    try:
        ask_all(todo, ask, record, judge.backend.concurrent, workers)
    finally:
        bar.close()

    verdicts, answers, errs, probs, from_lp = [], [], [], [], []
    for e, key in zip(episodes, keys):
        entry = entries.get(key)
        if entry is None:
            v, pt = Verdict(None, "error"), None
        else:
            v = parse_answer(entry["text"], entry["refused"])
            pt = p_true(entry["text"], v, entry["logprobs"])
        verdicts.append(v)
        answers.append(None if entry is None else entry["text"])
        errs.append(errors.get(key))
        from_lp.append(pt is not None)
        probs.append(pt if pt is not None else 0.5 if v.label is None else float(v.label))
    return JudgeRun(list(episodes), verdicts, answers, errs, np.array(probs, dtype=float), np.array(from_lp),
                    judge.describe(examples), counts)


def judge_report(run: JudgeRun, extra: dict | None = None) -> dict:
    """The report `spom eval` writes (accuracy, AUROC, ECE, per task / failure mode), abstentions
    scored as the module says, with the judge's own keys (JudgeRun.extra)."""
    from spom.evaluate import episode_report
    from spom.metrics import auroc, ece

    labels = np.array([e.label for e in run.episodes], dtype=bool)
    # The hard decisions, an abstention on the wrong side of the threshold: counted as wrong.
    hard = np.array([float(d) if d is not None else float(not y) for d, y in zip(run.decisions, labels)])
    report = episode_report(run.episodes, hard, THRESHOLD)
    report.update(auroc=auroc(labels, run.probs), ece=ece(labels, run.probs, THRESHOLD),
                  brier=float(np.mean((run.probs - labels) ** 2)))
    return {**report, **run.extra(), **(extra or {})}


def save_judge_report(report: dict, path, run: JudgeRun) -> list[Path]:
    """The report JSON, its confusion matrix (hard decisions) and reliability diagram (probs)."""
    from spom.evaluate import save_report

    return save_report(report, path, run.episodes, run.probs)
