"""Shared fixtures: a small synthetic dataset in the SP-RT-1 layout, and a model trained on it.

The images carry a learnable rule (a success turns the after image's top half white), so a few
epochs give a model whose predictions are not arbitrary.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest
import torch

from spom.data.layout import DatasetWriter, read_dataset
from spom.presets import get_preset


def pytest_configure(config):
    # The test models are tiny: on a shared 2-core machine, syncing two torch threads costs far
    # more than it saves (5x under load), so the suite runs torch on one.
    torch.set_num_threads(1)
    # ... and so do the CLI calls in it and the spom processes it starts (spom.threads).
    os.environ["SPOM_THREADS"] = "1"


@pytest.fixture(autouse=True)
def no_api_settings(monkeypatch):
    """Tests set the API keys and servers they use: a developer's own must not leak in."""
    for name in ("OPENAI_API_KEY", "OPENAI_BASE_URL", "OPENAI_EMBED_API_KEY", "OPENAI_EMBED_BASE_URL",
                 "GEMINI_API_KEY", "GOOGLE_API_KEY", "GEMINI_BASE_URL"):
        monkeypatch.delenv(name, raising=False)


TASKS = {"drawer-open": ["open the drawer", "pull the drawer open"],
         "drawer-close": ["close the drawer", "push the drawer shut"]}


def make_images(rng, success: bool, size: int = 48):
    before = rng.integers(0, 120, (size, size, 3), dtype=np.uint8)
    after = before.copy()
    if success:
        after[: size // 2] = 255
    return before, after


def write_synthetic(root, counts=(("train", 24), ("valid", 8), ("test", 8)), seed: int = 0,
                    narratives: bool = False, frames: bool = False, source: str = "synthetic",
                    new_frames: bool = False):
    """frames: validation and test episodes get 4 frames (a success turns at frame 2) and
    success_frame, as SP-MW builds them; copies of before / after, or with new_frames images of
    their own (each frame a little noise away), as a real video's."""
    rng = np.random.default_rng(seed)
    n = 0
    with DatasetWriter(root) as w:
        for split, k in counts:
            for i in range(k):
                task = list(TASKS)[i % 2]
                success = i % 3 != 0
                mode = None if success else ("early_stop" if i % 2 else "instruction_swap")
                before, after = make_images(rng, success)
                extra = {"task": task, "failure_mode": mode, "source": source, "seed": n}
                if narratives:  # what a captioner would say about each image
                    extra["narrative_before"] = "in the image, the drawer is closed."
                    extra["narrative_after"] = ("in the image, the top is bright white." if success
                                                else "in the image, nothing has changed.")
                video = frames and split in ("valid", "test")
                if video:
                    extra["success_frame"] = 2 if success else None
                fs = ([before, before, after, after] if success else [before] * 4) if video else ()
                if new_frames:
                    fs = [np.clip(f.astype(int) + rng.integers(-3, 4, f.shape), 0, 255).astype(np.uint8) for f in fs]
                w.write(f"episode{n}", split, TASKS[task][(i // 2) % 2], before, after, success, extra, frames=fs)
                n += 1
    return root


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("synthetic") / "data", frames=True)


@pytest.fixture(scope="session")
def test_episode(synthetic_dataset):
    """A successful test episode of the synthetic dataset."""
    return read_dataset(synthetic_dataset).split("test")[1]


def run(capsys, *argv):
    """The CLI in-process: (exit code, stdout, stderr)."""
    from spom.cli import main

    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def tiny_preset(epochs: int = 3):
    p = get_preset("offline")
    return dataclasses.replace(
        p, decoder=dataclasses.replace(p.decoder, d_model=32, n_heads=2, ff=64),
        train=dataclasses.replace(p.train, epochs=epochs, batch_size=8))


@pytest.fixture(scope="session")
def trained_run(synthetic_dataset, tmp_path_factory):
    """A run folder (checkpoint, train_report.json) trained on the synthetic dataset."""
    from spom.experiment import train_run

    out = tmp_path_factory.mktemp("run")
    cache = tmp_path_factory.mktemp("cache")
    # 10 epochs: the offline preset's 2×2 grid of stage 3 learns this rule in 10 (test 8/8; 8:
    # 7/8, 6: at chance), stage 5's 2×2 grid did in 6 and its 7×7 grid in 3
    train_run(read_dataset(synthetic_dataset), out, tiny_preset(epochs=10), seeds=(0, 1), cache_dir=cache,
              progress=False)
    return out


def preset_file(folder, preset) -> str:
    """A preset written as the TOML file a user would pass to --preset."""
    from pathlib import Path

    path = Path(folder) / f"{preset.name}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(preset.to_toml())
    return str(path)


def check_held_out_sentences(ds, sentences: dict) -> None:
    """A build's test-paraphrase split: every test episode again, the same images and label,
    in its instruction task's held-out sentence (`sentences`), never a frame; and no train,
    valid or test episode says a held-out sentence."""
    from pathlib import Path

    test, asked = ds.split("test"), ds.split("test-paraphrase")
    assert [e.id for e in asked] == [f"{e.id}-paraphrase" for e in test] and test
    for e, a in zip(test, asked):
        assert (a.extra["of_episode"], a.label, a.failure_mode) == (e.id, e.label, e.failure_mode)
        assert a.instruction == sentences[e.extra["instruction_task"]] != e.instruction
        assert Path(a.before).read_bytes() == Path(e.before).read_bytes() and not a.frames
        assert Path(a.after).read_bytes() == Path(e.after).read_bytes()
    assert not {e.instruction for s in ("train", "valid", "test") for e in ds.split(s)} & set(sentences.values())


def slow_episodes(module: str, seconds: float = 1.0) -> str:
    """An interrupt_build prelude that makes each episode of `module`'s builder take `seconds`
    longer, so the signal comes mid-build even on a quiet machine (two workers once wrote all 8
    Meta-World episodes before it)."""
    return ("import time\n"
            f"import {module} as b\n"
            "make = b._EpisodeMaker.make\n"
            "def slow(self, plan):\n"
            f"    time.sleep({seconds})\n"
            "    return make(self, plan)\n"
            "b._EpisodeMaker.make = slow\n")


def interrupt_build(tmp_path, out, call: str, sig, prelude: str = "") -> None:
    """Run `call` (a builder call writing to `out`) as a script in its own process group, so
    SIGINT reaches its workers too, as Ctrl-C in a terminal does; send `sig` once two episode
    folders exist; then leave what a kill in the middle of DatasetWriter.write leaves behind:
    episodes noted as pending, a temp folder, a half-made folder. `prelude` runs at import, in
    the workers as well (they re-import the script)."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    # Ctrl-C's handler restored first: a process started in the background by a non-interactive
    # shell (as CI may run the suite) inherits SIGINT ignored, and would not stop at all.
    code = (f"import signal\n{prelude}"
            "if __name__ == '__main__':\n"
            "    signal.signal(signal.SIGINT, signal.default_int_handler)\n"
            f"    {call}\n")
    script = tmp_path / "build.py"
    script.write_text(code)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent.parent / "src"),
                                                        os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, str(script)], start_new_session=True, env=env,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 90
        while time.time() < deadline and proc.poll() is None:
            if len([d for d in out.glob("*/episode*") if d.is_dir()]) >= 2:
                break
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, sig)
        proc.wait(timeout=30)
    assert sig in (signal.SIGINT, signal.SIGKILL)
    assert len(json.loads((out / "info.json").read_text())) < 8, "build ended before the signal"
    (out / "train" / ".tmp-episode7").mkdir(parents=True, exist_ok=True)
    (out / "test" / "episode99").mkdir(parents=True, exist_ok=True)
    with open(out / ".spom-pending", "a") as f:
        f.write("train/episode7\ntest/episode99\n")
