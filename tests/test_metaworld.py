"""SP-MW builder: real Meta-World rollouts, rendered small and short to keep the tests quick."""

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from conftest import check_held_out_sentences, interrupt_build, slow_episodes

from spom.data import read_dataset
from spom.data.instructions import ANTONYMS, INSTRUCTIONS, swap_task
from spom.data.metaworld import DEFAULT_HELDOUT_TASKS, DEFAULT_TASKS, FAILURE_MODES, build_metaworld
from spom.data.metaworld.builder import _Options, _plan
from spom.errors import SpomError

os.environ.setdefault("MUJOCO_GL", "egl")

# Seed 39 plans every kind within 8 episodes of these two tasks: an instruction swap in the
# test split, all three policy failures, test-split successes.
ARGS = dict(episodes=8, tasks=["drawer-open", "drawer-close"], size=64, frames=4, seed=39,
            progress=False)


def files(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    return build_metaworld(tmp_path_factory.mktemp("mw") / "SP-MW", workers=1, **ARGS)


def test_same_seed_same_bytes_with_parallel_workers(built, tmp_path):
    again = build_metaworld(tmp_path / "again", workers=2, **ARGS)
    assert files(again) == files(built)


def test_labels_come_with_failure_modes(built):
    ds = read_dataset(built, strict=True)
    eps = ds.all_episodes()
    assert len(eps) == 8 and not ds.problems
    for ep in eps:
        assert {"task", "source", "seed", "failure_mode", "camera", "steps"} <= set(ep.extra)
        assert ep.extra["source"] == "metaworld" and ep.extra["camera"] == "corner"
        assert ep.instruction == ep.instruction.lower()
        if ep.label:
            assert ep.failure_mode is None
        else:
            assert ep.failure_mode in FAILURE_MODES
        with Image.open(ep.before) as a, Image.open(ep.after) as b:
            assert a.size == b.size == (64, 64)
            assert np.asarray(a).std() > 10  # a rendered scene, not a blank frame
    modes = {ep.failure_mode for ep in eps}
    assert modes == {None, *FAILURE_MODES}
    seeds = [ep.extra["seed"] for ep in eps]
    assert len(set(seeds)) == len(seeds)
    for ep in eps:
        if ep.failure_mode == "instruction_swap":
            assert ep.instruction in INSTRUCTIONS[ep.extra["instruction_task"]]
            assert ep.extra["instruction_task"] != ep.task


def test_valid_and_test_splits_have_frames(built):
    ds = read_dataset(built)
    for ep in ds.all_episodes():
        if ep.split in ("valid", "test"):
            assert len(ep.frames) == 4
            sf = ep.extra["success_frame"]
            if ep.label:
                assert sf is not None and 0 <= sf < 4
            if ep.failure_mode == "instruction_swap":
                assert sf is None
        else:
            assert ep.frames == [] and "success_frame" not in ep.extra
    assert {ep.split for ep in ds.all_episodes()} >= {"train", "valid", "test"}
    assert any(ep.frames and not ep.label for ep in ds.all_episodes())  # failures carry frames too


def test_card_written_with_build_options(built):
    card = json.loads((built / "card.json").read_text())
    assert card["build"]["seed"] == 39 and card["build"]["tasks"] == ARGS["tasks"]
    assert card["episodes"] == 8 and sum(card["tasks"].values()) == 8
    assert card["heldout_tasks"] == DEFAULT_HELDOUT_TASKS


@pytest.mark.parametrize("workers, sig", [(1, signal.SIGKILL), (2, signal.SIGINT)])
def test_interrupted_build_resumes_to_the_same_result(built, tmp_path, workers, sig):
    out = tmp_path / "interrupted"
    interrupt_build(tmp_path, out, f"build_metaworld({str(out)!r}, workers={workers}, **{ARGS!r})", sig,
                    "from spom.data.metaworld import build_metaworld\n" + slow_episodes("spom.data.metaworld.builder"))
    build_metaworld(out, workers=1, **ARGS)
    assert files(out) == files(built)


def test_rebuilding_with_other_options_is_refused(built, tmp_path):
    with pytest.raises(SpomError, match="another build"):
        build_metaworld(built, workers=1, **{**ARGS, "seed": 40})


@pytest.mark.parametrize("kwargs, bad", [({"tasks": ["drawer-open", "drawer-opne"]}, "drawer-opne"),
                                         ({"camera": "side"}, "side"),
                                         ({"frames": 1}, "frames")])
def test_bad_options_are_named(tmp_path, kwargs, bad):
    with pytest.raises(SpomError, match=bad):
        build_metaworld(tmp_path / "x", episodes=2, progress=False, **kwargs)
    assert not (tmp_path / "x").exists()


def test_plan_mix_and_splits():
    opts = _Options(seed=0, tasks=tuple(DEFAULT_TASKS), cameras=("corner",), size=224, frames=16)
    plans = _plan(opts, 3000)
    kinds = [p.kind for p in plans]
    negatives = [k for k in kinds if k != "success"]
    assert 0.30 <= len(negatives) / len(kinds) <= 0.40
    assert 0.35 <= negatives.count("instruction_swap") / len(negatives) <= 0.45
    splits = [p.split for p in plans]
    assert abs(splits.count("train") - 2100) <= 20 and abs(splits.count("test") - 450) <= 10
    for kind in set(kinds):  # every split gets its share of every kind
        of_kind = [p.split for p in plans if p.kind == kind]
        assert abs(of_kind.count("test") / len(of_kind) - 0.15) < 0.02, kind
    counts = [sum(p.task == t for p in plans) for t in DEFAULT_TASKS]
    assert max(counts) - min(counts) <= 1
    assert _plan(opts, 100) == plans[:100]  # a longer build extends a shorter one


def test_task_lists_and_instructions():
    assert len(DEFAULT_TASKS) >= 20 and not set(DEFAULT_TASKS) & set(DEFAULT_HELDOUT_TASKS)
    assert "handle-press" not in DEFAULT_TASKS
    assert set(DEFAULT_TASKS + DEFAULT_HELDOUT_TASKS) <= set(INSTRUCTIONS)
    for task, sentences in INSTRUCTIONS.items():  # every task a --tasks may name
        assert len(set(sentences)) >= 3
        assert all(s == s.lower().strip() and s.replace(" ", "").isalpha() for s in sentences)
    for a, b in ANTONYMS.items():
        assert ANTONYMS[b] == a and a in INSTRUCTIONS and b in INSTRUCTIONS
    assert {"drawer-open", "door-open", "window-open", "faucet-open"} <= set(ANTONYMS)
    rng = np.random.default_rng(0)
    for task in DEFAULT_TASKS:
        picks = {swap_task(task, DEFAULT_TASKS, rng) for _ in range(50)}
        assert task not in picks
        if task in ANTONYMS:
            assert ANTONYMS[task] in picks
    assert "button-press" not in {swap_task("button-press-topdown", ["button-press"], rng)
                                  for _ in range(50)}


def test_cli_builds_and_reports_bad_task(tmp_path, capsys):
    from spom.cli import main

    out = tmp_path / "cli"
    assert main(["data", "metaworld", "--out", str(out), "--episodes", "3", "--tasks", "drawer-open",
                 "--size", "32", "--frames", "2", "--workers", "1", "--heldout-paraphrases"]) == 0
    info = json.loads((out / "info.json").read_text())
    assert len([n for n in info if not n.endswith("-paraphrase")]) == 3 and (out / "card.json").exists()
    assert json.loads((out / "card.json").read_text())["build"]["heldout_paraphrases"] is True
    capsys.readouterr()
    assert main(["data", "metaworld", "--out", str(tmp_path / "bad"), "--tasks", "drawer-opne"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "drawer-opne" in err[0]


RANDOMISED = {**ARGS, "randomize": "full", "heldout_cameras": ["corner2", "corner3"],
              "heldout_tasks": ["button-press"]}


@pytest.fixture(scope="module")
def randomised(tmp_path_factory) -> Path:
    return build_metaworld(tmp_path_factory.mktemp("mwr") / "SP-MW", workers=1, **RANDOMISED)


def test_the_default_build_records_no_scene(built):
    info = json.loads((built / "info.json").read_text())
    assert not any("scene" in e or "of_episode" in e for e in info.values())
    assert "randomize" not in json.loads((built / "card.json").read_text())["build"]


def test_a_randomised_build_draws_a_scene_per_episode_shared_by_its_images(randomised, built):
    ds = read_dataset(randomised)
    plain = read_dataset(built)
    scenes = [e.extra["scene"] for e in ds.all_episodes()]
    assert all(s["level"] == "full" for s in scenes)
    assert len({json.dumps(s, sort_keys=True) for s in scenes}) == len(scenes)  # episodes differ
    for e, p in zip(ds.split("test"), plain.split("test")):
        assert e.id == p.id and e.label == p.label and e.instruction == p.instruction  # same rollouts
        ours, theirs = np.asarray(Image.open(e.before), dtype=float), np.asarray(Image.open(p.before), dtype=float)
        assert np.abs(ours - theirs).mean() > 3  # seen otherwise
    card = json.loads((randomised / "card.json").read_text())
    assert card["build"]["randomize"] == "full" and card["build"]["heldout_cameras"] == ["corner2", "corner3"]


def test_a_build_with_held_out_tasks_has_the_same_other_episodes(built, tmp_path):
    """Held-out tasks add episodes and change none: no training instruction is one of theirs."""
    grown = build_metaworld(tmp_path / "with", workers=1, **{**ARGS, "heldout_tasks": ["sweep", "button-press"]})
    ours = {k: v for k, v in files(grown).items() if k.startswith(("train/", "valid/", "test/"))}
    assert ours == {k: v for k, v in files(built).items() if k.startswith(("train/", "valid/", "test/"))}
    info, plain = json.loads((grown / "info.json").read_text()), json.loads((built / "info.json").read_text())
    assert {k: v for k, v in info.items() if k in plain} == plain
    unseen = {s for t in ("sweep", "button-press") for s in INSTRUCTIONS[t]}
    assert not {e["description"] for k, e in info.items() if not k.startswith("task-")} & unseen
    # nor would any swap draw one (tasks without an antonym swap into the pool of the build's tasks)
    from spom.data.build import rng
    from spom.data.metaworld.builder import _EpisodeMaker

    opts = _Options(seed=0, tasks=("hammer", "basketball", "dial-turn"), cameras=("corner",), size=64, frames=4,
                    heldout_tasks=("sweep", "button-press"))
    swaps = {_EpisodeMaker(opts).swapped_task("hammer", rng(i)) for i in range(200)}
    assert swaps == {"basketball", "dial-turn"}


def test_held_out_tasks_are_episodes_training_never_sees(randomised):
    ds = read_dataset(randomised, strict=True)
    unseen = ds.split("test-task")
    assert [e.id for e in unseen] == ["task-episode0"]  # 3 per 20 build episodes
    assert {e.extra["task"] for e in unseen} == {"button-press"}
    assert "button-press" not in {e.extra["task"] for s in ("train", "valid", "test") for e in ds.split(s)}
    e = unseen[0]
    assert e.label is (e.extra["failure_mode"] is None) and e.extra["source"] == "metaworld" and not e.frames
    if e.label:
        assert e.instruction in INSTRUCTIONS["button-press"]
    card = json.loads((randomised / "card.json").read_text())
    assert card["build"]["heldout_tasks"] == card["heldout_tasks"] == ["button-press"]
    assert card["splits"]["test-task"]["episodes"] == 1


def test_the_plan_of_held_out_tasks_leaves_the_build_s_own_unchanged():
    tasks = tuple(DEFAULT_TASKS)
    plain = _plan(_Options(seed=0, tasks=tasks, cameras=("corner",), size=224, frames=16), 3000)
    opts = _Options(seed=0, tasks=tasks, cameras=("corner",), size=224, frames=16,
                    heldout_tasks=tuple(DEFAULT_HELDOUT_TASKS))
    plans = _plan(opts, 3000)
    assert plans[:3000] == plain
    unseen = plans[3000:]
    assert len(unseen) == 450 and {p.split for p in unseen} == {"test-task"}
    assert len({p.name for p in plans}) == len(plans)  # no name, hence no folder, shared
    counts = [sum(p.task == t for p in unseen) for t in DEFAULT_HELDOUT_TASKS]
    assert max(counts) - min(counts) <= 1
    negatives = [p.kind for p in unseen if p.kind != "success"]
    assert 0.30 <= len(negatives) / len(unseen) <= 0.40 and "instruction_swap" in negatives
    assert {p.key for p in unseen}.isdisjoint(p.key for p in plain)  # draws of their own


def test_held_out_cameras_see_every_test_episode_and_nothing_else(randomised):
    ds = read_dataset(randomised)
    test, moved = ds.split("test"), ds.split("test-camera")
    assert [e.id for e in moved] == [f"{e.id}-heldout" for e in test]
    for e, m in zip(test, moved):
        assert m.extra["of_episode"] == e.id and m.label == e.label and m.instruction == e.instruction
        assert m.extra["camera"] in ("corner2", "corner3") and e.extra["camera"] == "corner"
        assert m.extra["scene"] != e.extra["scene"] and not m.frames
    seen_in_training = {e.extra["camera"] for s in ("train", "valid") for e in ds.split(s)}
    assert seen_in_training == {"corner"}


def test_a_randomised_build_is_deterministic_and_resumes(randomised, tmp_path):
    again = build_metaworld(tmp_path / "parallel", workers=2, **RANDOMISED)
    assert files(again) == files(randomised)
    short = build_metaworld(tmp_path / "short", workers=1, **{**RANDOMISED, "episodes": 5})
    # a kill between an episode and its held-out copy: the copy is made on the rerun
    info = json.loads((short / "info.json").read_text())
    copy = next(n for n in info if n.endswith("-heldout"))
    del info[copy]
    (short / "info.json").write_text(json.dumps(info))
    import shutil

    shutil.rmtree(short / "test-camera" / copy)
    extended = build_metaworld(short, workers=1, **RANDOMISED)
    assert files(extended) == files(randomised)


@pytest.mark.parametrize("kwargs, bad", [({"heldout_cameras": ["corner"]}, "also a training camera"),
                                         ({"heldout_cameras": ["side"]}, "side"),
                                         ({"randomize": "heavy"}, "--randomize"),
                                         ({"heldout_tasks": ["drawer-open"]}, "also a training task"),
                                         ({"heldout_tasks": ["sweeep"]}, "sweeep.*--heldout-tasks"),
                                         ({"extra_cameras": ["corner"]}, "--extra-cameras corner: already a --camera"),
                                         ({"extra_cameras": ["corner4"], "heldout_cameras": ["corner4"]},
                                          "--heldout-cameras corner4: also a training camera"),
                                         ({"extra_cameras": ["cornr4"]}, "cornr4.*--extra-cameras"),
                                         ({"orbit_views": -1}, "--orbit-views")])
def test_bad_scene_options_are_named(tmp_path, kwargs, bad):
    with pytest.raises(SpomError, match=bad):
        build_metaworld(tmp_path / "x", episodes=2, progress=False, **kwargs)
    assert not (tmp_path / "x").exists()


def test_held_out_cameras_and_tasks_can_be_added_to_a_build_made_without_them(built, tmp_path):
    import shutil

    out = tmp_path / "grown"
    shutil.copytree(built, out)
    grown = build_metaworld(out, workers=1, **{**ARGS, "heldout_cameras": ["corner3"], "heldout_tasks": ["sweep"]})
    ds = read_dataset(grown)
    assert len(ds.split("test-camera")) == len(ds.split("test")) > 0
    assert [e.extra["task"] for e in ds.split("test-task")] == ["sweep"]
    assert {k: v for k, v in files(grown).items() if k.startswith(("train/", "valid/", "test/"))} == \
        {k: v for k, v in files(built).items() if k.startswith(("train/", "valid/", "test/"))}
    with pytest.raises(SpomError, match="another build"):  # but not swapped for others once there
        build_metaworld(out, workers=1, **{**ARGS, "heldout_cameras": ["corner2"], "heldout_tasks": ["sweep"]})
    with pytest.raises(SpomError, match="another build"):
        build_metaworld(out, workers=1, **{**ARGS, "heldout_cameras": ["corner3"], "heldout_tasks": ["button-press"]})


def test_extra_cameras_add_training_views_of_the_same_rollouts(built, tmp_path):
    """Each training episode seen again from each extra camera: its label, instruction and
    rollout, another viewpoint; validation and test stay as they were. Added to a build made
    without them, they give the bytes a build made with them gives."""
    import shutil

    out = tmp_path / "grown"
    shutil.copytree(built, out)
    grown = build_metaworld(out, workers=1, **{**ARGS, "extra_cameras": ["corner4", "topview"]})
    ds, plain = read_dataset(grown, strict=True), read_dataset(built)
    train = plain.split("train")
    views = {e.id: e for e in ds.split("train")}
    assert len(views) == 3 * len(train)
    for e in train:
        for camera in ("corner4", "topview"):
            v = views[f"{e.id}-{camera}"]
            assert (v.label, v.instruction, v.extra["seed"]) == (e.label, e.instruction, e.extra["seed"])
            assert v.extra["camera"] == camera and v.extra["of_episode"] == e.id and not v.frames
            ours, theirs = np.asarray(Image.open(v.after), dtype=float), np.asarray(Image.open(e.after), dtype=float)
            assert np.abs(ours - theirs).mean() > 10  # another viewpoint
    assert {k: v for k, v in files(grown).items() if k.startswith(("valid/", "test/"))} == \
        {k: v for k, v in files(built).items() if k.startswith(("valid/", "test/"))}
    assert json.loads((grown / "card.json").read_text())["build"]["extra_cameras"] == ["corner4", "topview"]
    assert files(build_metaworld(tmp_path / "fresh", workers=2, **{**ARGS, "extra_cameras": ["corner4", "topview"]})) \
        == files(grown)
    for other in ([], ["corner4"]):  # once there, neither dropped nor changed by a rerun
        with pytest.raises(SpomError, match="another build"):
            build_metaworld(out, workers=1, **{**ARGS, "extra_cameras": other})


def test_orbit_cameras_look_at_the_table_away_from_the_held_out_directions():
    from spom.data.build import rng
    from spom.data.metaworld.scene import AZIMUTH_GAP, ORBIT_RANGES, draw_orbit

    avoid = [-33.0, 178.0]  # one near the wrap-around
    for i in range(300):
        orbit = draw_orbit(rng(i), avoid)
        assert all(abs((orbit.azimuth_deg - a + 180) % 360 - 180) >= AZIMUTH_GAP for a in avoid)
        assert ORBIT_RANGES["elevation_deg"][0] <= orbit.elevation_deg <= ORBIT_RANGES["elevation_deg"][1]
        pos, quat = orbit.pose()
        w, x, y, z = quat
        # the camera's -z axis (its view) points at the target, its y axis (image up) upwards
        view = -np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        to_target = np.asarray(orbit.target) - pos
        assert np.allclose(view, to_target / np.linalg.norm(to_target), atol=1e-6)
        assert 2 * (y * z + w * x) > 0
        assert np.isclose(np.linalg.norm(to_target), orbit.distance_m)


def test_orbit_views_add_training_views_from_unseen_directions(built, tmp_path):
    from spom.data.metaworld.scene import AZIMUTH_GAP, azimuth_of

    grown = build_metaworld(tmp_path / "orbit", workers=1, **{**ARGS, "orbit_views": 2,
                                                               "heldout_cameras": ["corner2", "corner3"]})
    ds, plain = read_dataset(grown, strict=True), read_dataset(built)
    views = {e.id: e for e in ds.split("train")}
    assert len(views) == 3 * len(plain.split("train"))
    heldout = [azimuth_of(p) for p in ((1.3, -0.2), (0.9, 0.0))]  # corner2, corner3 (Meta-World's XML)
    drawn = []
    for e in plain.split("train"):
        for i in range(2):
            v = views[f"{e.id}-orbit{i}"]
            assert (v.label, v.instruction, v.extra["camera"], v.extra["of_episode"]) == (e.label, e.instruction, "orbit", e.id)
            az = v.extra["orbit"]["azimuth_deg"]
            assert all(abs((az - a + 180) % 360 - 180) >= AZIMUTH_GAP for a in heldout)
            drawn.append(az)
            with Image.open(v.before) as a, Image.open(e.before) as b:
                assert np.asarray(a).std() > 10 and np.abs(np.asarray(a, float) - np.asarray(b, float)).mean() > 10
    assert len(set(drawn)) == len(drawn)  # a camera of its own per view
    assert {k: v for k, v in files(grown).items() if k.startswith(("valid/", "test/"))} == \
        {k: v for k, v in files(built).items() if k.startswith(("valid/", "test/"))}
    assert json.loads((grown / "card.json").read_text())["build"]["orbit_views"] == 2


def test_held_out_sentences_ask_every_test_episode_in_words_no_other_split_uses(built, tmp_path):
    """test-paraphrase: each test episode's images and label again, its instruction task's
    held-out sentence as the instruction. Added to a build made without it, the other splits'
    bytes stay as they were; once there, a rerun without it is refused."""
    import shutil

    from spom.data.instructions import HELD_OUT_SENTENCES

    out = tmp_path / "grown"
    shutil.copytree(built, out)
    grown = build_metaworld(out, workers=1, **{**ARGS, "heldout_paraphrases": True})
    check_held_out_sentences(read_dataset(grown, strict=True), HELD_OUT_SENTENCES)
    assert {k: v for k, v in files(grown).items() if k.startswith(("train/", "valid/", "test/"))} == \
        {k: v for k, v in files(built).items() if k.startswith(("train/", "valid/", "test/"))}
    assert json.loads((grown / "card.json").read_text())["build"]["heldout_paraphrases"] is True
    assert files(build_metaworld(tmp_path / "fresh", workers=2, **{**ARGS, "heldout_paraphrases": True})) \
        == files(grown)
    with pytest.raises(SpomError, match="another build"):
        build_metaworld(out, workers=1, **ARGS)


def test_every_task_has_a_held_out_sentence_of_its_own():
    from spom.data.instructions import HELD_OUT_SENTENCES

    assert set(HELD_OUT_SENTENCES) == set(INSTRUCTIONS)
    every = [s for ss in INSTRUCTIONS.values() for s in ss]
    assert not set(HELD_OUT_SENTENCES.values()) & set(every)
    assert len(set(HELD_OUT_SENTENCES.values())) == len(HELD_OUT_SENTENCES)
