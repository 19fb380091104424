"""Made once with spom 0.1.0 at commit 7676a76 (before the redesign): checkpoints in the old
format, and the probabilities they gave, so the tests can check that they still load and agree."""
import dataclasses, json, sys, shutil
from pathlib import Path
import numpy as np, torch
sys.path.insert(0, "tests")
torch.set_num_threads(1)
from conftest import write_synthetic, tiny_preset
from spom.data.layout import read_dataset
from spom.experiment import train_run
import spom

out = Path("tests/data/legacy"); tmp = Path("/tmp/legacy"); shutil.rmtree(tmp, ignore_errors=True)
for name, narr in (("frozen", False), ("narratives", True)):
    data = write_synthetic(tmp / f"data-{name}", counts=(("train", 16), ("valid", 6), ("test", 6)), narratives=narr)
    p = tiny_preset(epochs=8)
    p = dataclasses.replace(p, decoder=dataclasses.replace(p.decoder, d_model=16, n_heads=2, ff=32, head_hidden=16))
    train_run(read_dataset(data), tmp / f"run-{name}", p, seeds=(0,), cache_dir=tmp / "cache", progress=False, log=lambda *_: None)
    dst = out / name
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(tmp / f"run-{name}" / "checkpoint", dst)
    pred = spom.load(dst)
    eps = read_dataset(data).split("test")[:3]
    rows = []
    for i, e in enumerate(eps):
        shutil.copy(e.before, out / f"{name}-{i}-before.jpg"); shutil.copy(e.after, out / f"{name}-{i}-after.jpg")
        nb, na = (e.extra.get("narrative_before"), e.extra.get("narrative_after"))
        rows.append({"instruction": e.instruction, "before": f"{name}-{i}-before.jpg", "after": f"{name}-{i}-after.jpg",
                     "narrative_before": nb if narr else None, "narrative_after": na if narr else None,
                     "p_success": pred.predict(e.instruction, e.before, e.after, nb if narr else None, na if narr else None)})
    (out / f"{name}-expected.json").write_text(json.dumps(rows, indent=1) + "\n")
