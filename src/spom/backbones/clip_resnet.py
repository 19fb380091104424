"""OpenAI CLIP with a ResNet image tower (RN50 / RN101 / ...), written out so it needs no
torchvision or open_clip: the modified ResNet (3-conv stem, anti-aliased strides, attention
pooling) and the causal text transformer, loading the OpenAI / open_clip state dict unchanged.

    clip-rn:<checkpoint file | folder | hub id>        pooled (1×512 for RN101), grid (layer3, 196×1024)
    clip-rn-text:<checkpoint file | folder | hub id>   pooled: the text embedding (1×512)
    clip-rn101, clip-rn101-text                          the paper's OpenAI RN101 weights

A checkpoint is OpenAI's TorchScript `RN101.pt` (its state_dict() holds the weights; the `clip`
package keeps it in ~/.cache/clip), or open_clip's `open_clip_model.safetensors` /
`open_clip_pytorch_model.bin` (hub repo `timm/resnet101_clip.openai`); `clip-rn101` prefers
OpenAI's own download, ~/.cache/clip/RN101.pt (or $CLIP_CACHE/RN101.pt). The architecture is read
off the tensor shapes, as OpenAI's build_model does. The text side needs CLIP's BPE tokenizer:
`vocab.json` + `merges.txt` (or `tokenizer.json`) next to the checkpoint or in the hub repo, or
OpenAI's `bpe_simple_vocab_16e6.txt.gz` next to the checkpoint.

A TorchScript archive is code as well as weights: `torch.jit.load` runs it. One that the user
names (a preset, `--sr`, `clip-rn101`) loads; one named only by a spom checkpoint (made by
someone else, perhaps) loads when it is one of OpenAI's published archives (by SHA-256, as the
`clip` package checks them) or when SPOM_TRUST_TORCHSCRIPT is 1 or lists the file
(os.pathsep-separated paths), and is refused otherwise. Safetensors and pickled state dicts
(read with weights_only) are data only.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import warnings
import zipfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from spom.backbones.hf import not_loaded, quiet_transformers
from spom.backbones.imageprep import CLIPTransform
from spom.backbones.registry import Backbone, TrainableImageBackbone, naming_checkpoint, register, register_prefix
from spom.errors import SpomError

RN101_HUB = "timm/resnet101_clip.openai"
OPEN_CLIP_FILES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")
OPENAI_BPE = "bpe_simple_vocab_16e6.txt.gz"
# Kept in the OpenAI archive's state dict next to the weights; not parameters.
_NON_WEIGHTS = ("input_resolution", "context_length", "vocab_size")
TRUST_ENV = "SPOM_TRUST_TORCHSCRIPT"
# SHA-256 of OpenAI's CLIP ResNet archives: the hash in each download URL of the `clip` package.
OPENAI_SHA256 = {
    "afeb0e10f9e5a86da6080e35cf09123aca3b358a0c3e3b6c78a7b63bc04b6762": "RN50",
    "8fa8567bab74a42d41c5915025a8e4538c3bdbe8804a470a72f30b0d94fab599": "RN101",
    "7e526bd135e493cef0776de27d5f42653e6b4c8bf9e0f653bb11773263205fdd": "RN50x4",
    "52378b407f34354e150460fe41077663dd5b39c54cd0bfd2b27167a4a06ec9aa": "RN50x16",
    "be1cfb55d75a9666199fb2206c106743da0f6468c9d327f3e0d0a543a9919d9c": "RN50x64",
}


@dataclass(frozen=True)
class CLIPResNetConfig:
    embed_dim: int = 512
    image_resolution: int = 224
    vision_layers: tuple[int, ...] = (3, 4, 23, 3)  # RN101
    vision_width: int = 64
    context_length: int = 77
    vocab_size: int = 49408
    text_width: int = 512
    text_heads: int = 8
    text_layers: int = 12

    @staticmethod
    def from_state_dict(sd: dict) -> "CLIPResNetConfig":
        def count(prefix, depth):
            return len({k.split(".")[depth] for k in sd if k.startswith(prefix)})

        grid = round((sd["visual.attnpool.positional_embedding"].shape[0] - 1) ** 0.5)
        width = sd["ln_final.weight"].shape[0]
        return CLIPResNetConfig(
            embed_dim=sd["text_projection"].shape[1], image_resolution=grid * 32,
            vision_layers=tuple(count(f"visual.layer{b}.", 2) for b in (1, 2, 3, 4)),
            vision_width=sd["visual.layer1.0.conv1.weight"].shape[0],
            context_length=sd["positional_embedding"].shape[0], vocab_size=sd["token_embedding.weight"].shape[0],
            text_width=width, text_heads=width // 64, text_layers=count("transformer.resblocks.", 2))


# ---- image tower -------------------------------------------------------------------------------

class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        # Anti-aliased stride: an average pool after conv2 instead of a strided convolution.
        self.avgpool = nn.AvgPool2d(stride) if stride > 1 else nn.Identity()
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.downsample = None
        if stride > 1 or inplanes != planes * 4:
            self.downsample = nn.Sequential(OrderedDict([
                ("-1", nn.AvgPool2d(stride)),
                ("0", nn.Conv2d(inplanes, planes * 4, 1, bias=False)),
                ("1", nn.BatchNorm2d(planes * 4)),
            ]))

    def forward(self, x):
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.avgpool(F.relu(self.bn2(self.conv2(out))))
        out = self.bn3(self.conv3(out))
        return F.relu(out + (x if self.downsample is None else self.downsample(x)))


class AttentionPool2d(nn.Module):
    """Multi-head attention of the mean feature (plus position embeddings) over the whole map."""

    def __init__(self, spatial: int, dim: int, heads: int, out_dim: int):
        super().__init__()
        self.positional_embedding = nn.Parameter(torch.randn(spatial**2 + 1, dim) / dim**0.5)
        self.k_proj, self.q_proj, self.v_proj = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.c_proj = nn.Linear(dim, out_dim)
        self.heads = heads

    def forward(self, x):
        x = x.flatten(2).transpose(1, 2)  # N×HW×C
        x = torch.cat([x.mean(dim=1, keepdim=True), x], dim=1) + self.positional_embedding
        n, length, c = x.shape
        split = lambda t: t.reshape(n, -1, self.heads, c // self.heads).transpose(1, 2)  # noqa: E731
        q, k, v = split(self.q_proj(x[:, :1])), split(self.k_proj(x)), split(self.v_proj(x))
        out = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(n, 1, c)
        return self.c_proj(out)[:, 0]


class ModifiedResNet(nn.Module):
    def __init__(self, layers, out_dim: int, heads: int, resolution: int, width: int):
        super().__init__()
        self.conv1 = nn.Conv2d(3, width // 2, 3, stride=2, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(width // 2)
        self.conv2 = nn.Conv2d(width // 2, width // 2, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width // 2)
        self.conv3 = nn.Conv2d(width // 2, width, 3, padding=1, bias=False)
        self.bn3 = nn.BatchNorm2d(width)
        self.avgpool = nn.AvgPool2d(2)
        inplanes = width
        stages = []
        for i, blocks in enumerate(layers):
            planes, stride = width * 2**i, 1 if i == 0 else 2
            stage = [Bottleneck(inplanes, planes, stride)]
            inplanes = planes * 4
            stage += [Bottleneck(inplanes, planes) for _ in range(1, blocks)]
            stages.append(nn.Sequential(*stage))
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.attnpool = AttentionPool2d(resolution // 32, width * 32, heads, out_dim)

    def forward(self, x) -> tuple[torch.Tensor, torch.Tensor]:
        """(pooled embedding N×out_dim, layer3 map N×16·width×res/16×res/16)."""
        for conv, bn in ((self.conv1, self.bn1), (self.conv2, self.bn2), (self.conv3, self.bn3)):
            x = F.relu(bn(conv(x)))
        grid = self.layer3(self.layer2(self.layer1(self.avgpool(x))))
        return self.attnpool(self.layer4(grid)), grid


# ---- text tower --------------------------------------------------------------------------------

class QuickGELU(nn.Module):  # what OpenAI's CLIP was trained with
    def forward(self, x):
        return x * torch.sigmoid(1.702 * x)


class ResidualAttentionBlock(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.ln_1 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(OrderedDict([("c_fc", nn.Linear(width, width * 4)), ("gelu", QuickGELU()),
                                              ("c_proj", nn.Linear(width * 4, width))]))
        self.ln_2 = nn.LayerNorm(width)

    def forward(self, x, mask):
        h = self.ln_1(x)
        x = x + self.attn(h, h, h, attn_mask=mask, need_weights=False)[0]
        return x + self.mlp(self.ln_2(x))


class Transformer(nn.Module):
    def __init__(self, width: int, layers: int, heads: int):
        super().__init__()
        self.resblocks = nn.ModuleList(ResidualAttentionBlock(width, heads) for _ in range(layers))

    def forward(self, x, mask):
        for block in self.resblocks:
            x = block(x, mask)
        return x


class CLIPResNet(nn.Module):
    """Both towers, parameter names as in OpenAI's / open_clip's CLIP (state dicts load as they are)."""

    def __init__(self, cfg: CLIPResNetConfig, image: bool = True, text: bool = True):
        super().__init__()
        self.cfg = cfg
        if image:
            self.visual = ModifiedResNet(cfg.vision_layers, cfg.embed_dim, cfg.vision_width * 32 // 64,
                                         cfg.image_resolution, cfg.vision_width)
        if text:
            self.token_embedding = nn.Embedding(cfg.vocab_size, cfg.text_width)
            self.positional_embedding = nn.Parameter(torch.empty(cfg.context_length, cfg.text_width).normal_(std=0.01))
            self.transformer = Transformer(cfg.text_width, cfg.text_layers, cfg.text_heads)
            self.ln_final = nn.LayerNorm(cfg.text_width)
            self.text_projection = nn.Parameter(torch.randn(cfg.text_width, cfg.embed_dim) * cfg.text_width**-0.5)

    def encode_image(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.visual(pixels)

    def encode_text(self, ids: torch.Tensor, eot: torch.Tensor) -> torch.Tensor:
        """ids: N×L token ids; eot: N, the position of each text's end-of-text token."""
        length = ids.shape[1]
        causal = torch.full((length, length), float("-inf")).triu_(1)
        x = self.token_embedding(ids) + self.positional_embedding[:length]
        x = self.ln_final(self.transformer(x, causal))
        return x[torch.arange(len(ids)), eot] @ self.text_projection

    def load_towers(self, sd: dict) -> None:
        """Strict for the towers built; the other tower's weights are skipped."""
        own = self.state_dict()
        # BatchNorm's step counters do not matter in eval mode; some exports leave them out.
        missing = [k for k in own if k not in sd and not k.endswith("num_batches_tracked")]
        if missing:
            raise SpomError(f"CLIP ResNet checkpoint lacks {len(missing)} weights (first: {missing[0]!r})")
        self.load_state_dict({k: sd[k] for k in own if k in sd}, strict=False)


# ---- loading -----------------------------------------------------------------------------------

def _read_state_dict(path: Path, trusted: bool = False) -> dict:
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        sd = load_file(str(path))
    elif _is_torchscript(path):  # by what it holds: a .bin can be TorchScript too
        _may_run(path, trusted)
        try:
            with warnings.catch_warnings():  # torch.jit is deprecated, but it is OpenAI's format
                warnings.simplefilter("ignore")
                sd = torch.jit.load(str(path), map_location="cpu").state_dict()
        except RuntimeError as e:
            raise SpomError(f"{path}: not a CLIP checkpoint ({str(e).splitlines()[0]})") from None
    else:  # a pickled state dict (open_clip .bin)
        try:
            sd = torch.load(str(path), map_location="cpu", weights_only=True)
        except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as e:
            raise SpomError(f"{path}: not a CLIP checkpoint ({str(e).splitlines()[0]})") from None
    if not isinstance(sd, dict):
        raise SpomError(f"{path}: not a CLIP checkpoint (holds a {type(sd).__name__}, not a state dict)")
    sd = sd.get("state_dict", sd)  # an open_clip training checkpoint
    sd = {k.removeprefix("module."): v for k, v in sd.items() if k not in _NON_WEIGHTS}
    if "visual.attnpool.positional_embedding" not in sd:
        raise SpomError(f"{path}: not a CLIP ResNet checkpoint (no visual.attnpool weights)")
    return {k: v.float() if v.is_floating_point() else v for k, v in sd.items()}


def _is_torchscript(path: Path) -> bool:
    """A TorchScript archive: a zip with code (and constants.pkl, as torch tells them apart)."""
    try:
        with zipfile.ZipFile(path) as z:
            return any(n.count("/") == 1 and n.endswith("/constants.pkl") for n in z.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def _may_run(path: Path, trusted: bool) -> None:
    """Refuses a TorchScript file named only by a checkpoint (see the module docstring)."""
    if trusted or naming_checkpoint() is None:
        return
    trust = os.environ.get(TRUST_ENV, "")
    if trust == "1" or path.resolve() in {Path(p).expanduser().resolve() for p in trust.split(os.pathsep) if p}:
        return
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    if digest.hexdigest() in OPENAI_SHA256:
        return
    raise SpomError(f"{path}: a TorchScript file named by the checkpoint, not by you: loading it would run the "
                    f"code inside it, and a checkpoint is data, not code; if you trust this file, set "
                    f"{TRUST_ENV}=1 (or {TRUST_ENV}={path})")


def resolve_checkpoint(source: str) -> tuple[Path, str]:
    """(checkpoint file, where its tokenizer lives: the file's folder or the hub repo id)."""
    path = Path(source).expanduser()
    if path.is_file():
        return path, str(path.parent)
    if path.is_dir():
        for name in OPEN_CLIP_FILES + ("RN101.pt",):
            if (path / name).is_file():
                return path / name, str(path)
        raise SpomError(f"{path}: no CLIP checkpoint in this folder (looked for {', '.join(OPEN_CLIP_FILES)}, RN101.pt)")
    if source.startswith((".", "/", "~")) or source.endswith((".pt", ".bin", ".safetensors")):
        raise SpomError(f"CLIP checkpoint {source!r} does not exist")
    from huggingface_hub import hf_hub_download

    first_error = None
    for name in OPEN_CLIP_FILES:
        try:
            return Path(hf_hub_download(source, name)), source
        except Exception as e:  # noqa: BLE001 - hub errors have many types; the first one is reported
            first_error = first_error or e
    raise SpomError(not_loaded("CLIP model", source, first_error,
                               "a checkpoint file or folder ('clip-rn:/path/to/RN101.pt' in the preset)"))


def load_clip_resnet(source: str, image: bool = True, text: bool = True, trusted: bool = False) -> CLIPResNet:
    """trusted: the source is spom's own choice (clip-rn101), not the checkpoint's."""
    path, _ = resolve_checkpoint(source)
    sd = _read_state_dict(path, trusted)
    model = CLIPResNet(CLIPResNetConfig.from_state_dict(sd), image=image, text=text)
    model.load_towers(sd)
    return model.eval()


def _rn101_source() -> str:
    """OpenAI's own download (the `clip` package's cache) if present, else the hub copy."""
    openai = Path(os.environ.get("CLIP_CACHE", "~/.cache/clip")).expanduser() / "RN101.pt"
    return str(openai) if openai.is_file() else RN101_HUB


# ---- backbones ---------------------------------------------------------------------------------

class CLIPResNetImage(TrainableImageBackbone):

    def __init__(self, source: str, label: str | None = None, trusted: bool = False):
        self.net = load_clip_resnet(source, text=False, trusted=trusted)
        cfg = self.net.cfg
        self.transform = CLIPTransform(cfg.image_resolution)
        self.id = f"clip-rn:{label or source}@{self.transform.tag()}"
        g = cfg.image_resolution // 16
        self.outputs = {"pooled": (1, cfg.embed_dim), "grid": (g * g, cfg.vision_width * 16)}

    def preprocess(self, batch: list) -> torch.Tensor:
        return self.transform(batch)

    def forward_batch(self, pixels: torch.Tensor) -> dict[str, torch.Tensor]:
        pooled, grid = self.net.encode_image(pixels)
        return {"pooled": pooled[:, None, :], "grid": grid.flatten(2).transpose(1, 2).contiguous()}


class CLIPResNetText(Backbone):
    kind = "text"

    def __init__(self, source: str, label: str | None = None, trusted: bool = False):
        path, tokenizer_at = resolve_checkpoint(source)
        self.model = load_clip_resnet(source, image=False, trusted=trusted)
        self.tokenizer = _tokenizer(tokenizer_at, path, self.model.cfg.vocab_size)
        self.context = self.model.cfg.context_length
        self.id = f"clip-rn-text:{label or source}@tok{self.context}"
        self.outputs = {"pooled": (1, self.model.cfg.embed_dim)}

    @torch.no_grad()
    def encode(self, batch: list[str]) -> dict[str, torch.Tensor]:
        # <|startoftext|> text <|endoftext|>, cut at the context length; the embedding is read at
        # the end-of-text token. The causal mask makes what follows it irrelevant, so padding to
        # the longest text gives OpenAI's 77-token result at a fraction of the cost.
        enc = self.tokenizer(batch, padding=True, truncation=True, max_length=self.context,
                             return_tensors="pt").to(self.device)
        eot = enc["attention_mask"].sum(1) - 1
        return {"pooled": self.model.encode_text(enc["input_ids"], eot)[:, None, :]}


def _tokenizer(where: str, checkpoint: Path, vocab_size: int):
    from transformers import CLIPTokenizer

    quiet_transformers()
    folder = Path(where)
    tok = None
    if (folder / OPENAI_BPE).is_file():
        tok = tokenizer_from_openai_bpe(folder / OPENAI_BPE)
    elif not folder.is_dir() or (folder / "tokenizer.json").is_file() or (
            (folder / "vocab.json").is_file() and (folder / "merges.txt").is_file()):
        try:
            tok = CLIPTokenizer.from_pretrained(where)
        except (OSError, ValueError, TypeError):
            pass
    # CLIPTokenizer builds an empty stand-in when files are missing: the size tells it apart.
    if tok is None or len(tok) != vocab_size:
        raise SpomError(
            f"CLIP tokenizer for {checkpoint} not found: put CLIP's vocab.json and merges.txt (e.g. from the "
            f"hub repo {RN101_HUB}) or OpenAI's {OPENAI_BPE} (shipped in the open_clip_torch wheel) next to "
            f"the checkpoint ({vocab_size} tokens)")
    return tok


def _bytes_to_unicode() -> dict[int, str]:
    """GPT-2 / CLIP byte-level alphabet: each byte as a printable character, in OpenAI's order
    (the printable bytes first), which fixes the first 512 token ids."""
    keep = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    rest = [b for b in range(256) if b not in keep]
    return {**{b: chr(b) for b in keep}, **{b: chr(256 + i) for i, b in enumerate(rest)}}


def tokenizer_from_openai_bpe(path: Path):
    """CLIPTokenizer with the vocabulary OpenAI's SimpleTokenizer derives from its merges file."""
    import gzip

    from transformers import CLIPTokenizer

    lines = gzip.open(path).read().decode("utf-8").split("\n")
    merges = [tuple(m.split()) for m in lines[1:49152 - 256 - 2 + 1] if m.strip()]  # OpenAI's slice
    alphabet = list(_bytes_to_unicode().values())
    vocab = alphabet + [c + "</w>" for c in alphabet] + ["".join(m) for m in merges]
    vocab += ["<|startoftext|>", "<|endoftext|>"]
    return CLIPTokenizer(vocab={t: i for i, t in enumerate(vocab)}, merges=merges)


register_prefix("clip-rn")(CLIPResNetImage)
register_prefix("clip-rn-text")(CLIPResNetText)
# Their file is the user's own download of OpenAI's archive (or the hub copy), whoever names them.
register("clip-rn101")(lambda: CLIPResNetImage(_rn101_source(), label="openai/RN101", trusted=True))
register("clip-rn101-text")(lambda: CLIPResNetText(_rn101_source(), label="openai/RN101", trusted=True))
