"""`spom predict`: P(success) for one instruction and image pair."""

from __future__ import annotations

import json

from spom.cli.common import operating_point_arg, runtime_args
from spom.errors import SpomError


def register(sub) -> None:
    pr = sub.add_parser("predict", help="P(success) for one instruction and image pair")
    pr.add_argument("--checkpoint", required=True, help="checkpoint or run folder, or a Hugging Face repo id")
    pr.add_argument("--instruction", required=True, help='what the robot was told, e.g. "open the drawer"')
    pr.add_argument("--before", required=True, help="image before the attempt (any size, RGB/gray/RGBA)")
    pr.add_argument("--after", required=True, help="image after the attempt")
    pr.add_argument("--narrative-before", default=None,
                    help="NR models without a narrator: the before image's narrative text")
    pr.add_argument("--narrative-after", default=None, help="the same for the after image")
    pr.add_argument("--json", action="store_true",
                    help="print the whole answer (decision, threshold, operating point, representations) as JSON")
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
