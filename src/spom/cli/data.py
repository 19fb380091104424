"""`spom data metaworld | panda | rt1 | lerobot | mix | augment | import`: build success-prediction datasets (spom.data)."""

from __future__ import annotations

from pathlib import Path


OUT_HELP = ("output folder (SP-RT-1 layout + card.json): new, empty, or an earlier build with the "
            "same options, which is continued")
D = " (default: %(default)s)"


def register(sub) -> None:
    data = sub.add_parser("data", help="build datasets").add_subparsers(dest="source", required=True)
    mw = data.add_parser("metaworld", help="SP-MW: success prediction data from Meta-World rollouts")
    mw.add_argument("--out", required=True, help=OUT_HELP)
    mw.add_argument("--episodes", type=int, default=200,
                    help="episodes in all; a larger number extends a finished build" + D)
    mw.add_argument("--tasks", nargs="+", default=None, metavar="TASK",
                    help="Meta-World tasks, e.g. drawer-open drawer-close (default: the 27 reliable ones)")
    mw.add_argument("--camera", nargs="+", default=["corner"],
                    help="one or more cameras; with several, each episode uses one of them" + D)
    mw.add_argument("--heldout-cameras", nargs="*", default=[], metavar="CAMERA",
                    help="also write every test episode seen from one of these cameras (never a training one) "
                         "to the split test-camera, e.g. corner2 corner3 (default: none)")
    mw.add_argument("--extra-cameras", nargs="*", default=[], metavar="CAMERA",
                    help="also write every training episode seen from each of these cameras, as more training "
                         "episodes: more viewpoints from the same rollouts, e.g. corner4 topview (default: none)")
    mw.add_argument("--orbit-views", type=int, default=0, metavar="K",
                    help="also write every training episode seen from K cameras drawn around the table (away "
                         "from the held-out cameras' directions), as more training episodes (default: 0)")
    mw.add_argument("--heldout-tasks", nargs="*", default=[], metavar="TASK",
                    help="tasks training never sees: the build adds episodes of them (3 per 20) to the split "
                         "test-task, e.g. plate-slide-side plate-slide-back-side button-press sweep pick-out-of-hole "
                         "(the demo's; default: none)")
    mw.add_argument("--heldout-paraphrases", action="store_true",
                    help="also write every test episode, the same images and label, with a sentence of its task "
                         "that no other split uses, to the split test-paraphrase (the demo's; default: off)")
    mw.add_argument("--randomize", choices=["none", "light", "full"], default="none",
                    help="per-episode camera pose, lighting and camera effects (blur, noise, JPEG, resolution); "
                         "before and after share them" + D)
    mw.add_argument("--size", type=int, default=224, help="image width and height in pixels" + D)
    mw.add_argument("--seed", type=int, default=0, help="seed of every choice: same seed, same files" + D)
    mw.add_argument("--workers", type=int, default=2, help="parallel simulator processes" + D)
    mw.add_argument("--frames", type=int, default=16,
                    help="video frames per validation and test episode (their `frames/`; 0: none)" + D)
    mw.set_defaults(func=metaworld)

    pa = data.add_parser("panda", help="SP-Panda: success prediction data from panda-gym (PyBullet) rollouts")
    pa.add_argument("--out", required=True, help=OUT_HELP)
    pa.add_argument("--episodes", type=int, default=200,
                    help="episodes in all; a larger number extends a finished build" + D)
    pa.add_argument("--tasks", nargs="+", default=None, metavar="TASK",
                    help="panda-gym tasks: reach push slide pick-and-place stack (default: those whose "
                         "scripted expert is reliable)")
    pa.add_argument("--camera", nargs="+", default=["front"],
                    help="one or more cameras (front side corner top left); with several, each episode "
                         "uses one of them" + D)
    pa.add_argument("--heldout-cameras", nargs="*", default=[], metavar="CAMERA",
                    help="also write every test episode seen from one of these cameras (never a training one) "
                         "to the split test-camera, e.g. side left (default: none)")
    pa.add_argument("--extra-cameras", nargs="*", default=[], metavar="CAMERA",
                    help="also write every training episode seen from each of these cameras, as more training "
                         "episodes: more viewpoints from the same rollouts, e.g. corner top (default: none)")
    pa.add_argument("--heldout-paraphrases", action="store_true",
                    help="also write every test episode, the same images and label, with a sentence of its task "
                         "that no other split uses, to the split test-paraphrase (default: off)")
    pa.add_argument("--size", type=int, default=224, help="image width and height in pixels" + D)
    pa.add_argument("--seed", type=int, default=0, help="seed of every choice: same seed, same files" + D)
    pa.add_argument("--workers", type=int, default=2, help="parallel simulator processes" + D)
    pa.add_argument("--frames", type=int, default=16,
                    help="video frames per validation and test episode (their `frames/`; 0: none)" + D)
    pa.set_defaults(func=panda)

    rt = data.add_parser("rt1", help="SP-RT-1 from RT-1 (fractal20220817_data), RLDS or LeRobot")
    _recipe_args(rt)
    rt.add_argument("--format", choices=["rlds", "lerobot"], default="rlds", help="layout of --source" + D)
    rt.add_argument("--split", default="train", help="RLDS split to read" + D)
    rt.add_argument("--camera", default="observation.images.image", help="LeRobot camera key" + D)
    rt.set_defaults(func=rt1)

    lr = data.add_parser("lerobot", help="success prediction data from any LeRobot dataset")
    _recipe_args(lr)
    lr.add_argument("--camera", required=True, help="camera key, e.g. observation.images.top")
    lr.set_defaults(func=lerobot)

    mx = data.add_parser("mix", help="several datasets as one (e.g. SP-MW and SP-Panda), platform recorded")
    mx.add_argument("sources", nargs="+", metavar="DATASET", help="dataset folders (at least two)")
    mx.add_argument("--out", required=True, help=OUT_HELP)
    mx.add_argument("--test-platform", default=None, metavar="PLATFORM",
                    help="hold this platform out whole (e.g. panda-gym): each of its rollouts (train, valid and "
                         "test, once each) goes to the split test-platform, none to training (default: none)")
    mx.add_argument("--link", action="store_true", help="symlink images instead of copying")
    mx.set_defaults(func=mix)

    au = data.add_parser("augment", help="K augmented views of every training episode, as episodes (features cached once)")
    au.add_argument("source", metavar="DATASET", help="dataset folder")
    au.add_argument("--out", required=True, help=OUT_HELP)
    au.add_argument("--views", type=int, default=2, help="augmented views per training episode" + D)
    au.add_argument("--seed", type=int, default=0, help="seed of every draw: same seed, same files" + D)
    au.add_argument("--link", action="store_true", help="symlink the source's images instead of copying")
    au.set_defaults(func=augment)

    im = data.add_parser("import", help="your own data from a CSV / JSON-lines manifest")
    im.add_argument("--manifest", required=True,
                    help="a .csv or .jsonl with columns instruction, before, after and optionally label, "
                         "split, task, any other")
    im.add_argument("--out", required=True, help=OUT_HELP)
    im.add_argument("--link", action="store_true", help="symlink images instead of copying")
    im.add_argument("--split", default="test", help="split of rows without one" + D)
    im.set_defaults(func=manifest)


def _recipe_args(q) -> None:  # the SP-RT-1 recipe (spom.data.recipe)
    q.add_argument("--source", required=True, help="the source dataset's folder")
    q.add_argument("--out", required=True, help=OUT_HELP)
    q.add_argument("--success-column", default=None,
                   help="frame column (value at the last frame) or episode field giving success (default: "
                        "the first of next.success, success, is_success, next.reward, reward; RLDS: the reward)")
    q.add_argument("--cleansing", default=None, help="file listing source episodes whose negative label is wrong")
    q.add_argument("--max-episodes", type=int, default=None, help="at most this many episodes (default: all)")
    q.add_argument("--max-positives", type=int, default=None,
                   help="at most this many successes; negatives fill up to --max-episodes (default: all)")
    q.add_argument("--split-sizes", type=int, nargs=3, default=[11915, 1000, 1000],
                   metavar=("TRAIN", "VALID", "TEST"), help="proportions, scaled to the total" + D)
    q.add_argument("--seed", type=int, default=0, help="seed of every choice: same seed, same files" + D)
    q.add_argument("--frames", type=int, default=0, help="evenly spaced video frames per episode" + D)


def _recipe_config(a):
    from spom.data.recipe import RecipeConfig

    return RecipeConfig(seed=a.seed, max_episodes=a.max_episodes, max_positives=a.max_positives,
                        split_sizes=tuple(a.split_sizes), frames=a.frames, cleansing=a.cleansing)


def _wrote(out) -> None:
    print(f"wrote {out} (card: {Path(out) / 'card.json'})")


def metaworld(a) -> None:
    from spom.data.metaworld import build_metaworld

    _wrote(build_metaworld(a.out, episodes=a.episodes, tasks=a.tasks, camera=a.camera, size=a.size,
                           seed=a.seed, workers=a.workers, frames=a.frames, randomize=a.randomize,
                           heldout_cameras=a.heldout_cameras, heldout_tasks=a.heldout_tasks,
                           extra_cameras=a.extra_cameras, orbit_views=a.orbit_views,
                           heldout_paraphrases=a.heldout_paraphrases))


def panda(a) -> None:
    from spom.data.panda import build_panda

    _wrote(build_panda(a.out, episodes=a.episodes, tasks=a.tasks, camera=a.camera, size=a.size, seed=a.seed,
                       workers=a.workers, frames=a.frames, heldout_cameras=a.heldout_cameras,
                       extra_cameras=a.extra_cameras, heldout_paraphrases=a.heldout_paraphrases))


def rt1(a) -> None:
    from spom.data.rt1 import build_rt1

    _wrote(build_rt1(a.source, a.out, a.format, _recipe_config(a), split=a.split, camera=a.camera,
                     success_column=a.success_column))


def lerobot(a) -> None:
    from spom.data.lerobot import LeRobotSource
    from spom.data.recipe import build

    source = LeRobotSource(a.source, camera=a.camera, success=a.success_column)
    _wrote(build(source, a.out, _recipe_config(a), Path(a.source).resolve().name))


def mix(a) -> None:
    from spom.data.mix import mix_datasets

    _wrote(mix_datasets(a.sources, a.out, test_platform=a.test_platform, link=a.link))


def augment(a) -> None:
    from spom.data.augment import augment_dataset

    _wrote(augment_dataset(a.source, a.out, views=a.views, seed=a.seed, link=a.link))


def manifest(a) -> None:
    from spom.data.manifest import import_manifest

    _wrote(import_manifest(a.manifest, a.out, link=a.link, default_split=a.split))
