"""`spom predict`: P(success) for one instruction and image pair."""

from __future__ import annotations

import json

from spom.cli.common import operating_point_arg, runtime_args
from spom.errors import SpomError


def register(sub) -> None:
    pr = sub.add_parser("predict", help="P(success) for one instruction and image pair")
    pr.add_argument("--checkpoint", required=True, help="checkpoint or run folder, or a Hugging Face repo id")
    pr.add_argument("--instruction", required=True)
    pr.add_argument("--before", required=True)
    pr.add_argument("--after", required=True)
    pr.add_argument("--narrative-before", default=None)
    pr.add_argument("--narrative-after", default=None)
    pr.add_argument("--json", action="store_true")
    operating_point_arg(pr)
    runtime_args(pr)
    pr.set_defaults(func=run)


def run(a) -> None:
    from spom.predict import Predictor

    if not a.instruction.strip():
        raise SpomError("--instruction: empty or whitespace-only instruction")
    pred = Predictor.load(a.checkpoint, a.device, a.precision, a.operating_point)
    answer = pred.decide(a.instruction, a.before, a.after, a.narrative_before, a.narrative_after)
    if a.json:
        print(json.dumps({**answer, "representations": pred.representations, "device": pred.device}))
    else:
        print(f"{answer['p_success']:.4f}")
