"""Whether a torch device named in params or on a command line is present on this machine, said
in one line before any work (torch's own errors come later, as tracebacks)."""

from __future__ import annotations

from core.errors import quote
from core.params import ParamsError


def device_problem(name: str) -> str | None:
    """None when `name` ("auto", "cpu", "cuda", "cuda:N", or another torch device) can be used
    here, else why not, in a few words."""
    import torch

    if name in ("auto", "cpu"):
        return None
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        return "not a device name (expected auto, cpu, cuda or cuda:N)"
    if device.type == "cuda":
        if not torch.cuda.is_available():
            return "no CUDA device on this machine (torch.cuda.is_available() is false)"
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            return f"this machine has {count} CUDA device{'s' if count != 1 else ''} (cuda:0 to cuda:{count - 1})"
        return None
    if device.type == "cpu":
        return None
    return f"{device.type} devices are not supported here (expected auto, cpu, cuda or cuda:N)"


def require_device(name: str, key: str = "evaluate.device") -> None:
    """A params error naming `key` when the device `name` cannot be used on this machine."""
    problem = device_problem(name)
    if problem:
        raise ParamsError(key, f"{quote(name)}: {problem}; set auto or cpu")
