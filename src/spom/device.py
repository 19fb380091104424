"""Where a model runs and at which precision: `--device auto|cpu|cuda|cuda:N|mps`, `--precision
fp32|bf16|fp16`.

`auto` is CUDA, else Apple's MPS, else the CPU. A device that is not there is one SpomError
line. Weights are stored device-independent (on the CPU) in every checkpoint; inputs move to the
device batch by batch, and results come back to the CPU.
"""

from __future__ import annotations

import contextlib
import re

import torch

from spom.errors import SpomError

PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def resolve_device(spec: str | torch.device | None = "auto") -> torch.device:
    if isinstance(spec, torch.device):
        return spec
    spec = (spec or "auto").strip().lower()
    if spec == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        return torch.device("mps") if _mps() else torch.device("cpu")
    if spec == "cpu":
        return torch.device("cpu")
    m = re.fullmatch(r"cuda(?::(\d+))?", spec)
    if m:
        if not torch.cuda.is_available():
            build = f"built with CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
            raise SpomError(f"--device {spec}: no CUDA GPU here (torch {torch.__version__}, {build}); "
                            "use --device cpu or auto")
        count = torch.cuda.device_count()
        if m.group(1) is not None and int(m.group(1)) >= count:
            raise SpomError(f"--device {spec}: this machine has {count} CUDA device(s) "
                            f"({', '.join(f'cuda:{i}' for i in range(count))})")
        return torch.device(spec)
    if spec == "mps":
        if not _mps():
            raise SpomError("--device mps: Apple's MPS backend is not available here; use --device cpu or auto")
        return torch.device("mps")
    raise SpomError(f"--device {spec!r}: expected auto, cpu, cuda, cuda:N or mps")


def _mps() -> bool:
    backend = getattr(torch.backends, "mps", None)
    return bool(backend is not None and backend.is_available())


def available_devices() -> list[str]:
    """Every device this machine has, CPU first: what the tests run their models on."""
    out = ["cpu"]
    if torch.cuda.is_available():
        out += [f"cuda:{i}" for i in range(torch.cuda.device_count())]
    if _mps():
        out.append("mps")
    return out


def check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise SpomError(f"--precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    return precision


def autocast(device: torch.device, precision: str = "fp32"):
    """Mixed precision for backbones and decoder (torch.autocast); fp32 is a no-op."""
    if check_precision(precision) == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=PRECISIONS[precision])


def describe(device: torch.device, precision: str = "fp32") -> str:
    """"cuda:0 (NVIDIA H100, bf16)", "cpu (fp32)": what every output says was used."""
    name = ""
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device) + ", "
    return f"{device} ({name}{precision})"
