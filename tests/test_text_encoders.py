"""Text backbones go through Hugging Face from_pretrained: tested on a tiny BERT that the test
builds from a config and saves, exactly the path a user's model id or folder takes."""

import pytest
import torch

from spom.backbones import create_backbone
from spom.errors import SpomError


def make_tiny_bert(folder):
    from transformers import BertConfig, BertModel, BertTokenizerFast

    words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", "open", "close", "the", "drawer", "door"]
    vocab = folder / "vocab.txt"
    folder.mkdir(parents=True, exist_ok=True)
    vocab.write_text("\n".join(words) + "\n")
    BertTokenizerFast(vocab_file=str(vocab)).save_pretrained(folder)
    torch.manual_seed(0)
    BertModel(BertConfig(vocab_size=len(words), hidden_size=32, num_hidden_layers=2,
                         num_attention_heads=2, intermediate_size=64)).save_pretrained(folder)
    return folder


def test_local_folder_loads_through_from_pretrained(tmp_path):
    bb = create_backbone(f"hf-text:{make_tiny_bert(tmp_path / 'tiny-bert')}")
    assert bb.kind == "text" and bb.outputs == {"tokens": (16, 32), "pooled": (1, 32), "pooler": (1, 32)}
    out = bb.encode(["open the drawer", "close the door now"])
    assert out["tokens"].shape == (2, 16, 32) and out["pooled"].shape == (2, 1, 32)
    assert out["tokens_mask"].sum(1).tolist() == [5, 6]  # [CLS] words [SEP], "now" → [UNK]
    assert torch.allclose(out["pooled"].norm(dim=-1), torch.ones(2, 1))


def test_minilm_from_pypi_separates_antonyms_weakly_when_pooled():
    bb = create_backbone("minilm-l6")
    out = bb.encode(["open the drawer", "close the drawer", "pick up the red block"])
    p = out["pooled"][:, 0]
    # docs/backbones.md: pooled MiniLM puts antonym instructions at cosine ~0.905.
    assert 0.85 < float(p[0] @ p[1]) < 0.95 and float(p[0] @ p[2]) < float(p[0] @ p[1])
    # At token level the differing verb is clearly apart.
    t = out["tokens"]
    assert float(torch.cosine_similarity(t[0, 1], t[1, 1], dim=0)) < 0.8


def test_missing_model_names_the_id_and_how_to_provide_it(tmp_path):
    with pytest.raises(SpomError, match=r"'.*no-such-model'.*HF_HOME.*local folder"):
        create_backbone(f"hf-text:{tmp_path / 'no-such-model'}")
