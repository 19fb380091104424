"""Dataset card numbers, checked on a tiny dataset built by hand."""

import json

import numpy as np

from spom.data import read_dataset
from spom.data.card import dataset_card, write_card
from spom.data.layout import DatasetWriter

EPISODES = [  # name, split, instruction, label, extra
    ("episode0", "train", "Open the drawer", True, {"task": "drawer-open", "failure_mode": None}),
    ("episode1", "train", "close  the drawer", False,
     {"task": "drawer-open", "failure_mode": "instruction_swap"}),
    ("episode2", "valid", "open the door", False,
     {"task": "door-open", "failure_mode": "early_stop"}),
    ("episode3", "test", "push the drawer shut", True,
     {"task": "drawer-close", "failure_mode": None}),
    ("episode4", "test", "push the drawer shut", None, {}),
]


def make_dataset(root):
    img = np.full((8, 8, 3), 128, np.uint8)
    with DatasetWriter(root) as w:
        for name, split, text, label, extra in EPISODES:
            w.write(name, split, text, img, img, label, extra)
    return root


def test_counts_and_language_statistics(tmp_path):
    card = dataset_card(read_dataset(make_dataset(tmp_path / "ds")))
    assert card["episodes"] == 5
    assert card["labels"] == {"failed": 2, "succeeded": 2, "unlabelled": 1}
    assert card["splits"] == {
        "train": {"episodes": 2, "failed": 1, "succeeded": 1},
        "valid": {"episodes": 1, "failed": 1},
        "test": {"episodes": 2, "succeeded": 1, "unlabelled": 1},
    }
    assert card["tasks"] == {"door-open": 1, "drawer-close": 1, "drawer-open": 2}
    assert card["failure_modes"] == {"early_stop": 1, "instruction_swap": 1}
    # tokens: open the drawer / close the drawer / open the door / push the drawer shut (x2)
    assert card["language"] == {"vocabulary_size": 7, "total_words": 17,
                                "mean_sentence_length": 3.4, "distinct_instructions": 4}
    assert card["malformed_episodes"] == 0


def test_card_of_an_episode_list_without_tasks(tmp_path):
    eps = read_dataset(make_dataset(tmp_path / "ds")).all_episodes()
    for ep in eps:
        ep.extra = {}  # as read from SP-RT-1: no task or failure mode fields
    card = dataset_card(eps)
    assert card["tasks"] == {} and card["failure_modes"] == {}
    assert card["episodes"] == 5 and "malformed_episodes" not in card
    assert dataset_card([])["language"]["mean_sentence_length"] == 0.0


def test_write_card_keeps_extra_and_the_dataset_readable(tmp_path):
    root = make_dataset(tmp_path / "ds")
    card = write_card(root, {"name": "tiny", "heldout_tasks": ["sweep"]})
    on_disk = json.loads((root / "card.json").read_text())
    assert on_disk == card and on_disk["name"] == "tiny" and on_disk["heldout_tasks"] == ["sweep"]
    assert on_disk["episodes"] == 5
    ds = read_dataset(root, strict=True)
    assert len(ds.all_episodes()) == 5
