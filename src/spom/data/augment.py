"""`spom data augment`: K augmented views of every training episode, written as episodes, so
their frozen features are computed once and cached like any image's (the cache is keyed by the
image's content, so the augmentation is part of the key) and training from features stays fast.

One episode's views share their draw: the same crop (position, scale, aspect), rotation and
colour jitter on before and after, as a fixed camera sees both; no flips (left and right matter
to instructions). Views differ from each other and from every other episode's. The rest of the
dataset is written unchanged; each view is `<episode>-aug<k>` in `train`, with `augmented_from`
and its draw (`augmentation`) in its info entry.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageEnhance, ImageFilter
from tqdm import tqdm

from spom.data.build import check_int, resumable_build, rng
from spom.data.images import load_rgb
from spom.data.layout import fingerprint, read_dataset
from spom.errors import SpomError

SCALE = (0.70, 1.0)  # share of the image's area a crop keeps
ASPECT = (0.9, 1.1)  # crop width / height, relative to the image's
ROTATE_DEG = 5.0
JITTER = {"brightness": (0.75, 1.25), "contrast": (0.75, 1.25), "saturation": (0.7, 1.3)}
BLUR = (0.0, 0.8)
AUGMENT_VERSION = 1  # bumped when the same options would draw or render other views


@dataclass(frozen=True)
class Augmentation:
    box: tuple  # crop (left, top, right, bottom), fractions of the image
    rotate: float  # degrees, about the crop's centre
    brightness: float
    contrast: float
    saturation: float
    blur: float  # Gaussian radius in pixels

    def to_dict(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else [round(x, 4) for x in v]) for k, v in asdict(self).items()}


def draw_augmentation(g: np.random.Generator) -> Augmentation:
    area = g.uniform(*SCALE)
    aspect = g.uniform(*ASPECT)
    w, h = min(1.0, np.sqrt(area * aspect)), min(1.0, np.sqrt(area / aspect))
    left, top = g.uniform(0, 1 - w), g.uniform(0, 1 - h)
    return Augmentation((float(left), float(top), float(left + w), float(top + h)),
                        float(g.uniform(-ROTATE_DEG, ROTATE_DEG)),
                        *(float(g.uniform(*JITTER[k])) for k in ("brightness", "contrast", "saturation")),
                        float(g.uniform(*BLUR)))


def augmented(image: np.ndarray, a: Augmentation) -> np.ndarray:
    """`image` (H × W × 3 uint8) under the draw `a`, at its own size."""
    im = Image.fromarray(image)
    w, h = im.size
    l, t, r, b = a.box
    im = im.rotate(a.rotate, resample=Image.BILINEAR, center=((l + r) / 2 * w, (t + b) / 2 * h))
    im = im.resize((w, h), Image.BICUBIC, box=(l * w, t * h, r * w, b * h))
    im = ImageEnhance.Brightness(im).enhance(a.brightness)
    im = ImageEnhance.Contrast(im).enhance(a.contrast)
    im = ImageEnhance.Color(im).enhance(a.saturation)
    if a.blur > 0:
        im = im.filter(ImageFilter.GaussianBlur(a.blur))
    return np.asarray(im)


def augment_dataset(source, out, views: int = 2, seed: int = 0, link: bool = False, progress: bool = True) -> Path:
    """Write the dataset at `source` to `out` with `views` augmented views of each training
    episode; return `out`. Resumable; a rerun with other options or a changed source is refused."""
    views = check_int("views", views, 1, 100)
    seed = check_int("seed", seed, 0)
    source, out = Path(source), Path(out)
    if out.resolve() == source.resolve() or out.resolve().is_relative_to(source.resolve()):
        raise SpomError(f"{out}: inside the source dataset {source}; write the augmented dataset elsewhere")
    ds = read_dataset(source, strict=True)
    if not ds.splits.get("train"):
        raise SpomError(f"{source}: no train split to augment")
    card = {"name": "augmented", "source": "augment",
            "build": {"source": str(source.resolve()), "fingerprint": fingerprint(ds), "views": views, "seed": seed,
                      "recipe": AUGMENT_VERSION}}
    order = {e.id: i for i, e in enumerate(ds.split("train"))}
    with resumable_build(out, card, "holds another augmentation (other source, views or seed); use another --out "
                         "folder", link=link) as writer:
        for ep in tqdm(ds.all_episodes(), desc="augment", unit="episode", disable=None if progress else True):
            if not writer.has(ep.id):
                writer.write(ep.id, ep.split, ep.instruction, ep.before, ep.after, ep.label, ep.extra, ep.frames)
            if ep.split != "train":
                continue
            before = after = None
            for k in range(views):
                name = f"{ep.id}-aug{k}"
                if writer.has(name):
                    continue
                if before is None:
                    before, after = load_rgb(ep.before), load_rgb(ep.after)
                a = draw_augmentation(rng(seed, order[ep.id], k))  # one draw for both images
                writer.write(name, "train", ep.instruction, augmented(before, a), augmented(after, a), ep.label,
                             {**ep.extra, "augmented_from": ep.id, "augmentation": a.to_dict()})
    return out
