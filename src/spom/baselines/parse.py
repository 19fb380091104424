"""A judge's answer text → success, failure or an abstention; and P(true) from the answer's
token log-probabilities where the API returned them.

Rules (docs/baselines.md):
- the first decisive word wins: true / yes / success(ful, fully) / succeeded / succeed(s)
  against false / no / failure / fail(ed, s) / unsuccessful(ly) / untrue; case, punctuation and
  markdown do not matter ("**True**", "Answer: false.");
- a negator up to three words before it in the same clause flips it ("not successful",
  "did not fail", "hasn't succeeded");
- words that only echo the question do not count: an option list ("'true' or 'false'",
  "yes/no", "neither true nor false") and a clause opened by "whether" or "if" ("I cannot tell
  whether it succeeded");
- no decisive word left: a refusal when the text declines or hedges ("I'm sorry", "cannot
  determine", "unclear"), else unparseable.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

POSITIVE = frozenset({"true", "yes", "success", "successful", "successfully", "succeeded", "succeed", "succeeds"})
NEGATIVE = frozenset({"false", "no", "failure", "failed", "fail", "fails", "unsuccessful", "unsuccessfully",
                      "untrue"})
_NEGATORS = frozenset({"not", "never", "cannot", "neither"})
_CLAUSE_END = frozenset(".!?;:,")
_QUESTION = frozenset({"whether", "if"})
_WINDOW = 3  # words before a decisive word that a negator may stand in

_TOKEN = re.compile(r"[a-z]+(?:'[a-z]+)*|[.!?;:,/]")
_REFUSAL = re.compile(
    r"\b(?:i'?m sorry|i am sorry|i apologi[sz]e|unclear|uncertain|ambiguous|not (?:sure|certain|clear)|"
    r"insufficient|not enough information|(?:cannot|can't|can not|unable to|not able to|impossible to|"
    r"not possible to|difficult to|hard to) (?:determine|tell|say|judge|assess|decide|know|verify|confirm|"
    r"answer|provide|help|assist|see))\b")


@dataclass(frozen=True)
class Verdict:
    label: bool | None  # None: an abstention
    kind: str  # "success", "failure", "refusal", "unparseable" or "error" (no answer came)
    start: int | None = None  # where the decisive word starts in the text
    negated: bool = False

    @property
    def answered(self) -> bool:
        return self.label is not None


def _polarity(word: str) -> bool | None:
    return True if word in POSITIVE else False if word in NEGATIVE else None


def _negated(word: str) -> bool:
    return word in _NEGATORS or word.endswith("n't")


def parse_answer(text: str | None, refused: bool = False) -> Verdict:
    """The verdict of one answer. refused: the API itself flagged a refusal (OpenAI's
    message.refusal, Gemini's block)."""
    if refused:
        return Verdict(None, "refusal")
    low = (text or "").lower().replace("\u2019", "'")
    tokens = [(m.group(), m.start()) for m in _TOKEN.finditer(low)]
    skip: set[int] = set()
    for i, (tok, start) in enumerate(tokens):
        pol = _polarity(tok)
        if pol is None or i in skip:
            continue
        # An option list: "true or false", "success/failure".
        if i + 2 < len(tokens) and tokens[i + 1][0] in ("or", "nor", "/") and _polarity(tokens[i + 2][0]) == (not pol):
            skip.add(i + 2)
            continue
        clause = []
        for prev, _ in reversed(tokens[:i]):
            if prev in _CLAUSE_END:
                break
            clause.append(prev)
        if _QUESTION & set(clause):
            continue
        negated = any(_negated(w) for w in clause[:_WINDOW])
        label = pol != negated
        return Verdict(label, "success" if label else "failure", start, negated)
    return Verdict(None, "refusal" if _REFUSAL.search(low) else "unparseable")


def _token_polarity(token: str) -> bool | None:
    """A token's class, where a token may be part of a word ("succ", " Tr"): the class of every
    decisive word it begins, None when it begins none or words of both classes."""
    t = token.strip().lower().strip("*'\"`_()[]:.,!")
    if not t.isalpha():
        return None
    pos = any(w.startswith(t) for w in POSITIVE)
    neg = any(w.startswith(t) for w in NEGATIVE)
    return pos if pos != neg else None


def p_true(text: str, verdict: Verdict, logprobs: list | None) -> float | None:
    """P(success) at the decisive word from the answer's tokens: the softmax mass of the
    true-class variants ("true", " True", "yes", "success", ...) over that of both classes,
    among the top candidates at that token. None (use the hard answer) without logprobs, for an
    abstention, a negated answer (its tokens' probabilities are of the word, not of the answer)
    or when the tokens do not spell the text.

    logprobs: per generated token, [chosen token, chosen logprob, [[alternative, logprob], ...]]."""
    if not logprobs or not verdict.answered or verdict.negated or verdict.start is None:
        return None
    at = 0
    for token, lp, alternatives in logprobs:
        end = at + len(token)
        if end > verdict.start and token.strip():  # this token spells the decisive word's start
            mass = {True: 0.0, False: 0.0}
            for alt, alt_lp in dict([(token, lp), *[tuple(a) for a in alternatives]]).items():
                pol = _token_polarity(alt)
                if pol is not None:
                    mass[pol] += math.exp(alt_lp)
            total = mass[True] + mass[False]
            return mass[True] / total if total > 0 and _token_polarity(token) is not None else None
        at = end
    return None
