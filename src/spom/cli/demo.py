"""`spom demo`: the main job on the embedded default (spom.demo)."""

from __future__ import annotations

from spom.cli.common import runtime_args


def register(sub) -> None:
    de = sub.add_parser("demo", help="the main job: build SP-MW, train, evaluate, predict")
    de.add_argument("--out", default="runs/demo", help="folder for the data, cache, models and report "
                    "(default: %(default)s)")
    de.add_argument("--episodes", type=int, default=None, help="SP-MW episodes to build (default: 1600)")
    de.add_argument("--seeds", type=int, nargs="+", default=None, help="training seeds (default: 0 1 2)")
    de.add_argument("--epochs", type=int, default=None, help="training epochs (default: 30, each rollout being seen from two cameras)")
    runtime_args(de)
    de.set_defaults(func=run)


def run(a) -> None:
    from spom.demo import run_demo

    run_demo(a.out, episodes=a.episodes, seeds=a.seeds, epochs=a.epochs, device=a.device, precision=a.precision)
