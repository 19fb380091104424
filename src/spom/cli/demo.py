"""`spom demo`: the main job on the embedded default (spom.demo)."""

from __future__ import annotations

from spom import demo_recipe as recipe
from spom.cli.common import runtime_args


def register(sub) -> None:
    de = sub.add_parser("demo", help="the main job: build SP-MW, train, evaluate, predict")
    de.add_argument("--out", default="runs/demo", help="folder for the data, cache, models and report "
                    "(default: %(default)s)")
    de.add_argument("--episodes", type=int, default=None, help=f"SP-MW episodes to build (default: {recipe.EPISODES})")
    de.add_argument("--seeds", type=int, nargs="+", default=None, help="training seeds (default: " + " ".join(map(str, recipe.SEEDS)) + ")")
    de.add_argument("--epochs", type=int, default=None, help=f"training epochs (default: {recipe.EPOCHS}, each rollout being seen "
                    f"from {1 + recipe.ORBIT_VIEWS} cameras)")
    runtime_args(de)
    de.set_defaults(func=run)


def run(a) -> None:
    from spom.demo import run_demo

    run_demo(a.out, episodes=a.episodes, seeds=a.seeds, epochs=a.epochs, device=a.device, precision=a.precision)
