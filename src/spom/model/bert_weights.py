"""Start the UNITER-style single stream (model/repformer.py, SingleStream) from pretrained
BERT-layout encoder weights: a UNITER checkpoint (ChenRocks/UNITER's `uniter-base.pt` /
`uniter-large.pt`, keys `uniter.encoder.layer.N...` or `encoder.layer.N...`), or a BERT
`model.safetensors` / `pytorch_model.bin` (keys `bert.encoder.layer.N...`), or a folder holding
one. Only the encoder layers carry over: UNITER's embeddings read Faster R-CNN region features
and BERT word ids, spom's tokens are frozen backbone features, so the projections, segment
embeddings, [CLS] and head are trained.

A BERT layer maps onto torch's post-LN TransformerEncoderLayer one to one: query / key / value
→ self_attn.in_proj (stacked), attention.output.dense → self_attn.out_proj, its LayerNorm →
norm1, intermediate.dense → linear1, output.dense → linear2, its LayerNorm → norm2. Older
checkpoints name LayerNorm parameters gamma / beta."""

from __future__ import annotations

import re
from pathlib import Path

import torch

from spom.errors import SpomError

WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")
_QUERY = re.compile(r"^(.*?)encoder\.layer\.(\d+)\.attention\.self\.query\.weight$")


def weights_file(path: str) -> Path:
    p = Path(path).expanduser()
    if p.is_dir():
        found = [p / f for f in WEIGHT_FILES if (p / f).is_file()]
        if not found:
            raise SpomError(f"decoder.init {p}: no {' or '.join(WEIGHT_FILES)} in the folder")
        return found[0]
    if not p.is_file():
        raise SpomError(f"decoder.init {p}: no such file or folder")
    return p


def read_state(path: Path) -> dict[str, torch.Tensor]:
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(str(path))
        state = torch.load(path, map_location="cpu", weights_only=True)  # tensors only: no code runs
    except Exception as e:  # torch and safetensors raise several types for bad files
        raise SpomError(f"decoder.init {path}: not a readable checkpoint ({type(e).__name__}: "
                        f"{(str(e).splitlines() or [''])[0]})") from None
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise SpomError(f"decoder.init {path}: not a state dict of tensors")
    return state


def _norm(state: dict, prefix: str) -> tuple[torch.Tensor, torch.Tensor]:
    for w, b in (("weight", "bias"), ("gamma", "beta")):
        if f"{prefix}.{w}" in state:
            return state[f"{prefix}.{w}"], state[f"{prefix}.{b}"]
    raise KeyError(f"{prefix}.weight")


def encoder_state(state: dict, prefix: str, layers: int) -> dict[str, torch.Tensor]:
    """The BERT layers under `prefix` (e.g. "uniter.encoder.layer.") as torch encoder-layer keys."""
    out = {}
    for i in range(layers):
        bert, ours = f"{prefix}{i}.", f"layers.{i}."
        q, k, v = (f"{bert}attention.self.{n}" for n in ("query", "key", "value"))
        out[ours + "self_attn.in_proj_weight"] = torch.cat([state[q + ".weight"], state[k + ".weight"],
                                                            state[v + ".weight"]])
        out[ours + "self_attn.in_proj_bias"] = torch.cat([state[q + ".bias"], state[k + ".bias"], state[v + ".bias"]])
        for theirs, mine in (("attention.output.dense", "self_attn.out_proj"), ("intermediate.dense", "linear1"),
                             ("output.dense", "linear2")):
            out[ours + mine + ".weight"] = state[f"{bert}{theirs}.weight"]
            out[ours + mine + ".bias"] = state[f"{bert}{theirs}.bias"]
        for theirs, mine in (("attention.output.LayerNorm", "norm1"), ("output.LayerNorm", "norm2")):
            out[ours + mine + ".weight"], out[ours + mine + ".bias"] = _norm(state, bert + theirs)
    return out


def load_encoder(encoder: torch.nn.TransformerEncoder, path: str) -> str:
    """Copy the checkpoint's BERT layers into `encoder` (its depth and width must match); returns
    what was loaded, in words, for the run's output."""
    file = weights_file(path)
    state = read_state(file)
    found = {}
    for key in state:
        m = _QUERY.match(key)
        if m:
            found.setdefault(m.group(1), set()).add(int(m.group(2)))
    if not found:
        raise SpomError(f"decoder.init {file}: no BERT-layout encoder layers (keys like "
                        "'uniter.encoder.layer.0.attention.self.query.weight')")
    base = min(found, key=len)  # the model's own encoder, not a nested one
    depth = max(found[base]) + 1
    prefix = f"{base}encoder.layer."
    width = state[f"{prefix}0.attention.self.query.weight"].shape[0]
    want_depth, want_width = len(encoder.layers), encoder.layers[0].self_attn.embed_dim
    if (depth, width) != (want_depth, want_width):
        raise SpomError(f"decoder.init {file}: holds {depth} layers of width {width}; the decoder config asks "
                        f"for {want_depth} of {want_width} (set decoder.enc_layers and decoder.d_model, n_heads, ff "
                        "to the checkpoint's: presets uniter-base and uniter-large have UNITER's)")
    try:
        mapped = encoder_state(state, prefix, depth)
        encoder.load_state_dict(mapped)
    except (KeyError, RuntimeError) as e:
        raise SpomError(f"decoder.init {file}: incomplete or mis-shaped BERT layer ({(str(e).splitlines() or [''])[0]})"
                        ) from None
    return f"{depth} BERT-layout encoder layers (width {width}) from {file}; projections, segments, [CLS], head trained"
