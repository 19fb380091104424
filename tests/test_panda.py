"""SP-Panda builder: real panda-gym rollouts, rendered small and short to keep the tests quick."""

import json
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from conftest import check_held_out_sentences, interrupt_build, slow_episodes

pytest.importorskip("pybullet")
pytest.importorskip("panda_gym")

from spom.data import read_dataset  # noqa: E402
from spom.data.build import rng  # noqa: E402
from spom.data.panda import CAMERAS, DEFAULT_TASKS, FAILURE_MODES, INSTRUCTIONS, TASKS, TaskEnv, build_panda  # noqa: E402
from spom.data.panda.builder import _plan  # noqa: E402
from spom.data.simulated import BuildOptions as _Options  # noqa: E402
from spom.data.panda.failures import Actor, degraded_rollout  # noqa: E402
from spom.data.panda.instructions import swap_candidates, swap_task  # noqa: E402
from spom.errors import SpomError  # noqa: E402

# Seed 278 plans every kind within 8 episodes of these two tasks (dropped_object included), an
# instruction swap and a success in the test split.
ARGS = dict(episodes=8, tasks=["reach", "pick-and-place"], size=64, frames=4, seed=278, progress=False,
            heldout_cameras=["side", "left"])
MODES = {*FAILURE_MODES, "dropped_object"}


def files(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    return build_panda(tmp_path_factory.mktemp("panda") / "SP-Panda", workers=1, **ARGS)


def test_same_seed_same_bytes_with_parallel_workers(built, tmp_path):
    again = build_panda(tmp_path / "again", workers=2, **ARGS)
    assert files(again) == files(built)


def test_labels_come_with_failure_modes(built):
    ds = read_dataset(built, strict=True)
    eps = [e for s in ("train", "valid", "test") for e in ds.split(s)]
    assert len(eps) == 8 and not ds.problems
    for ep in eps:
        assert {"task", "source", "seed", "failure_mode", "camera", "steps", "instruction_task"} <= set(ep.extra)
        assert ep.extra["source"] == "panda-gym" and ep.extra["camera"] == "front"
        assert ep.instruction == ep.instruction.lower()
        assert (ep.failure_mode is None) == ep.label
        with Image.open(ep.before) as a, Image.open(ep.after) as b:
            assert a.size == b.size == (64, 64)
            assert np.asarray(a).std() > 10  # a rendered scene, not a blank frame
            assert np.abs(np.asarray(a, float) - np.asarray(b, float)).mean() > 0.5  # the robot moved
    assert {ep.failure_mode for ep in eps} == {None, *MODES}
    seeds = [ep.extra["seed"] for ep in eps]
    assert len(set(seeds)) == len(seeds)
    for ep in eps:
        said = ep.extra["instruction_task"]
        assert ep.instruction in INSTRUCTIONS[said]
        if ep.failure_mode == "instruction_swap":
            assert said != ep.task and said in swap_candidates(ep.task)
        else:
            assert said == ep.task
        if ep.failure_mode == "dropped_object":
            assert ep.task == "pick-and-place"


def test_every_label_agrees_with_the_simulator(built):
    """Replaying each episode's seed (and its failure mode's draws) gives panda-gym's label."""
    ds = read_dataset(built)
    envs = {t: TaskEnv(t, 64) for t in ARGS["tasks"]}
    try:
        for ep in (e for s in ("train", "valid", "test") for e in ds.split(s)):
            env, seed, mode = envs[ep.task], ep.extra["seed"], ep.failure_mode
            if mode in (None, "instruction_swap"):
                run = env.rollout(seed, Actor(env.expert()))
            else:
                run = degraded_rollout(env, seed, mode, rng(seed, 1))
            assert run.steps == ep.extra["steps"], ep.id
            assert run.succeeded == (mode in (None, "instruction_swap")), ep.id
            assert env.is_success() == run.succeeded  # the sim's own check on the final state
    finally:
        for env in envs.values():
            env.close()


def test_valid_and_test_splits_have_frames(built):
    ds = read_dataset(built)
    eps = [e for s in ("train", "valid", "test") for e in ds.split(s)]
    for ep in eps:
        if ep.split in ("valid", "test"):
            assert len(ep.frames) == 4
            sf = ep.extra["success_frame"]
            if ep.label:
                assert sf is not None and 0 < sf < 4
            if ep.failure_mode == "instruction_swap":
                assert sf is None
        else:
            assert ep.frames == [] and "success_frame" not in ep.extra
    assert {ep.split for ep in eps} == {"train", "valid", "test"}
    assert any(ep.frames and not ep.label for ep in eps)  # failures carry frames too


def test_frames_0_gives_the_same_episodes_without_videos(built, tmp_path):
    bare = build_panda(tmp_path / "bare", workers=1, **{**ARGS, "frames": 0})
    with_videos = {(e.split, e.id): e for e in read_dataset(built).all_episodes()}
    eps = read_dataset(bare, strict=True).all_episodes()
    assert sorted((e.split, e.id) for e in eps) == sorted(with_videos)
    assert json.loads((bare / "card.json").read_text())["build"]["frames"] == 0
    for e in eps:
        assert e.frames == [] and "success_frame" not in e.extra
        twin = with_videos[e.split, e.id]
        assert (e.instruction, e.label) == (twin.instruction, twin.label)
        assert Path(e.before).read_bytes() == Path(twin.before).read_bytes()
        assert Path(e.after).read_bytes() == Path(twin.after).read_bytes()


def test_card_written_with_build_options(built):
    card = json.loads((built / "card.json").read_text())
    assert card["name"] == "SP-Panda" and card["source"] == "panda-gym"
    build = card["build"]
    assert build["seed"] == 278 and build["tasks"] == ARGS["tasks"] and build["camera"] == "front"
    assert build["size"] == 64 and build["frames"] == 4 and build["heldout_cameras"] == ["side", "left"]
    assert card["splits"]["test-camera"]["episodes"] == card["splits"]["test"]["episodes"] > 0
    assert sum(card["tasks"].values()) == card["episodes"]


def test_held_out_cameras_see_every_test_episode_and_nothing_else(built):
    ds = read_dataset(built)
    test, moved = ds.split("test"), ds.split("test-camera")
    assert [e.id for e in moved] == [f"{e.id}-heldout" for e in test]
    for e, m in zip(test, moved):
        assert m.extra["of_episode"] == e.id and m.label == e.label and m.instruction == e.instruction
        assert m.extra["camera"] in ("side", "left") and e.extra["camera"] == "front" and not m.frames
        with Image.open(e.before) as a, Image.open(m.before) as b:
            assert np.abs(np.asarray(a, float) - np.asarray(b, float)).mean() > 10  # seen otherwise
    assert {e.extra["camera"] for s in ("train", "valid") for e in ds.split(s)} == {"front"}


@pytest.mark.parametrize("workers, sig", [(1, signal.SIGKILL), (2, signal.SIGINT)])
def test_interrupted_build_resumes_to_the_same_result(built, tmp_path, workers, sig):
    out = tmp_path / "interrupted"
    interrupt_build(tmp_path, out, f"b.build_panda({str(out)!r}, workers={workers}, **{ARGS!r})", sig,
                    slow_episodes("spom.data.panda.builder"))
    build_panda(out, workers=1, **ARGS)
    assert files(out) == files(built)


def test_a_shorter_build_extends_and_a_lost_heldout_copy_is_remade(built, tmp_path):
    short = build_panda(tmp_path / "short", workers=1, **{**ARGS, "episodes": 6})
    info = json.loads((short / "info.json").read_text())
    copy = next(n for n in info if n.endswith("-heldout"))
    del info[copy]
    (short / "info.json").write_text(json.dumps(info))
    shutil.rmtree(short / "test-camera" / copy)
    assert files(build_panda(short, workers=1, **ARGS)) == files(built)


@pytest.mark.parametrize("change", [{"seed": 279}, {"size": 32}, {"heldout_cameras": ["side"]}])
def test_rebuilding_with_other_options_is_refused(built, change):
    before = files(built)
    with pytest.raises(SpomError, match="another build"):
        build_panda(built, workers=1, **{**ARGS, **change})
    assert files(built) == before


@pytest.mark.parametrize("kwargs, bad", [({"tasks": ["reach", "pussh"]}, "pussh"),
                                         ({"tasks": []}, "no panda-gym tasks"),
                                         ({"camera": "corner4"}, "corner4"),
                                         ({"heldout_cameras": ["front"]}, "also a training camera"),
                                         ({"heldout_cameras": ["back"]}, "back"),
                                         ({"extra_cameras": ["left"], "heldout_cameras": ["left"]}, "--heldout-cameras left: also a training"),
                                         ({"frames": 1}, "--frames"), ({"size": 8}, "--size"),
                                         ({"episodes": -1}, "--episodes"), ({"workers": 0}, "--workers"),
                                         ({"seed": 1.5}, "--seed")])
def test_bad_options_are_named(tmp_path, kwargs, bad):
    with pytest.raises(SpomError, match=bad):
        build_panda(tmp_path / "x", **{"episodes": 2, "progress": False, **kwargs})
    assert not (tmp_path / "x").exists()


def test_plan_is_shared_and_balanced():
    opts = _Options(seed=0, tasks=tuple(TASKS), cameras=("front", "side"), size=224, frames=16)
    plans = _plan(opts, 300)
    assert _plan(opts, 100) == plans[:100]
    for values in ([p.task for p in plans], [p.camera for p in plans]):
        counts = [values.count(v) for v in set(values)]
        assert max(counts) - min(counts) <= 1


def test_tasks_cameras_and_instructions():
    assert set(DEFAULT_TASKS) <= set(TASKS) and "reach" in DEFAULT_TASKS
    assert len(CAMERAS) >= 4
    for task in TASKS:
        sentences = INSTRUCTIONS[task]
        assert len(set(sentences)) == 3
        assert all(s == s.lower().strip() and s.replace(" ", "").isalpha() for s in sentences)
        assert swap_candidates(task) and task not in swap_candidates(task)
    # a swap never names what the episode may have done
    assert "push" not in swap_candidates("pick-and-place") and "reach" not in swap_candidates("push")
    r = np.random.default_rng(0)
    assert {swap_task("pick-and-place", ["reach", "pick-and-place"], r) for _ in range(20)} <= {"slide", "stack"}
    assert {swap_task("reach", ["reach", "pick-and-place"], r) for _ in range(20)} == {"pick-and-place"}


def test_cli_builds_and_reports_bad_task(tmp_path, capsys):
    from spom.cli import main

    out = tmp_path / "cli"
    assert main(["data", "panda", "--out", str(out), "--episodes", "3", "--tasks", "reach",
                 "--size", "32", "--frames", "2", "--workers", "1", "--camera", "side",
                 "--heldout-cameras", "top", "--heldout-paraphrases"]) == 0
    assert len(json.loads((out / "info.json").read_text())) >= 3
    assert json.loads((out / "card.json").read_text())["build"]["camera"] == "side"
    assert json.loads((out / "card.json").read_text())["build"]["heldout_paraphrases"] is True
    capsys.readouterr()
    assert main(["data", "panda", "--out", str(tmp_path / "bad"), "--tasks", "pussh"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pussh" in err[0]
    assert not (tmp_path / "bad").exists()


def test_an_episode_does_not_depend_on_the_episodes_simulated_before_it():
    """Seed 39's pick-and-place episode 5 came out otherwise after episode 0 in the same
    simulation (PyBullet's restored state kept something of the grasp before it); each episode
    now gets its own simulation, so a resumed build makes the bytes of an uninterrupted one."""
    from spom.data.panda.builder import _EpisodeMaker
    from spom.data.panda.sim import quiet_simulator

    quiet_simulator()
    opts = _Options(seed=39, tasks=("reach", "pick-and-place"), cameras=("front",), size=64, frames=4)
    plans = {p.index: p for p in _plan(opts, 8)}
    assert plans[0].task == plans[5].task == "pick-and-place"

    def after(history):
        maker = _EpisodeMaker(opts)
        try:
            return [np.asarray(maker.make(plans[i])[0]["after"]) for i in history][-1]
        finally:
            maker.close()

    assert np.array_equal(after([5]), after([0, 5]))


def test_extra_cameras_add_training_views_of_the_same_rollouts(built, tmp_path):
    grown = build_panda(tmp_path / "views", workers=1, **{**ARGS, "extra_cameras": ["top"]})
    ds, plain = read_dataset(grown, strict=True), read_dataset(built)
    views = {e.id: e for e in ds.split("train")}
    assert len(views) == 2 * len(plain.split("train")) > 0
    for e in plain.split("train"):
        v = views[f"{e.id}-top"]
        assert (v.label, v.instruction, v.extra["seed"], v.extra["camera"]) == (e.label, e.instruction, e.extra["seed"], "top")
        assert np.abs(np.asarray(Image.open(v.before), float) - np.asarray(Image.open(e.before), float)).mean() > 10
    assert {k: v for k, v in files(grown).items() if not k.startswith("train/") and k.endswith(".jpg")} == \
        {k: v for k, v in files(built).items() if not k.startswith("train/") and k.endswith(".jpg")}


def test_a_new_simulation_prints_nothing_to_stdout(capfd):
    """PyBullet prints its connection options from C at every new simulation, one per episode
    (the demo's 150 SP-Panda episodes gave its output 450 such lines); they are silenced, and
    what Python prints afterwards still comes through."""
    TaskEnv("reach", 32).close()
    print("after")
    out, _ = capfd.readouterr()
    assert "argv[" not in out and out.endswith("after\n")


def test_held_out_sentences_ask_every_test_episode_again_and_can_be_added(built, tmp_path):
    from spom.data.panda.instructions import HELD_OUT_SENTENCES

    assert set(HELD_OUT_SENTENCES) == set(INSTRUCTIONS)
    assert not set(HELD_OUT_SENTENCES.values()) & {s for ss in INSTRUCTIONS.values() for s in ss}
    out = tmp_path / "grown"
    shutil.copytree(built, out)
    grown = build_panda(out, workers=1, **{**ARGS, "heldout_paraphrases": True})
    check_held_out_sentences(read_dataset(grown, strict=True), HELD_OUT_SENTENCES)

    def images(root):
        return {k: v for k, v in files(root).items() if "/" in k and not k.startswith("test-paraphrase/")}

    assert images(grown) == images(built)  # the other splits as they were
    with pytest.raises(SpomError, match="another build"):  # once there, not dropped by a rerun
        build_panda(out, workers=1, **ARGS)
