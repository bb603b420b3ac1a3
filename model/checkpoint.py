"""Save and load models: one self-contained file (weights, config, vocabulary, class order) that
`load()` turns into a ready model; plus the training state used to resume."""

from __future__ import annotations

import hashlib
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any, cast

import torch
from torch import nn

from core.errors import InputError
from core.files import atomic_path
from model.config import ModelConfig
from model.network import VisuomotorRetinaNet, build_model
from model.vocab import Tokenizer

FORMAT = "nico-visuomotor/1"
MODEL_FILE = "model.pt"
CHECKSUM_KEY = "tensors_sha256"  # SHA-256 of the record's "model" tensors (tensor_checksum), checked on load


def unwrap(model: nn.Module) -> nn.Module:
    """The bare model inside a DistributedDataParallel wrapper (or the model itself)."""
    return cast(nn.Module, model.module) if hasattr(model, "module") else model


def model_record(
    model: nn.Module, config: ModelConfig, tokenizer: Tokenizer, step: int, joints: dict[str, Any] | None = None
) -> dict[str, Any]:
    """What a model file holds: weights on the CPU, config, vocabulary, class order, step, and
    optionally the joints' names and limits (to turn the normalised outputs into radians)."""
    bare = unwrap(model)
    return {
        "joints": joints,
        "format": FORMAT,
        "config": config.to_dict(),
        "vocab": list(tokenizer.itos),
        "class_names": list(config.class_names),
        "step": int(step),
        "model": {k: v.detach().cpu() for k, v in bare.state_dict().items()},
    }


def save_model(
    path: str | os.PathLike,
    model: nn.Module,
    config: ModelConfig,
    tokenizer: Tokenizer,
    step: int,
    joints: dict[str, Any] | None = None,
) -> None:
    """Write the self-contained model file atomically."""
    save_record(path, model_record(model, config, tokenizer, step, joints))


def tensor_checksum(tensors: dict[str, torch.Tensor]) -> str:
    """Hex SHA-256 of a state dict: every tensor's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name]
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name}: not a tensor ({type(t).__name__})")
        t = t.detach().cpu().contiguous()
        h.update(f"{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def check_checksum(record: dict[str, Any], path: str | os.PathLike, required: bool = True) -> None:
    """Refuse a record whose "model" tensors do not match the checksum saved with them (a
    damaged or altered file), with one line naming the file; one without a checksum too when
    `required` (a file written before checksums existed)."""
    saved = record.get(CHECKSUM_KEY)
    if saved is None:
        if required:
            raise InputError(path, CHECKSUM_KEY, "missing: written before tensor checksums, or not by save_record")
        return
    try:
        actual = tensor_checksum(record["model"])
    except (TypeError, KeyError, AttributeError, RuntimeError) as e:
        raise InputError(path, "model", f"cannot check the tensors: {e}") from e
    if actual != saved:
        raise InputError(
            path,
            CHECKSUM_KEY,
            f"the tensors' SHA-256 is {actual[:16]}..., not the saved {str(saved)[:16]}...: the file is "
            "damaged (restore it, e.g. `dvc checkout`, or retrain)",
        )


def save_record(path: str | os.PathLike, record: dict[str, Any]) -> None:
    """torch.save to a temporary name, then rename (an interrupted save leaves the old file),
    with the SHA-256 of the record's "model" tensors added (CHECKSUM_KEY), checked on load.

    Saved through a file object: torch names the archive's inner folder after a path it is
    given, so saving to the random temporary name made every file's bytes differ."""
    record = {**record, CHECKSUM_KEY: tensor_checksum(record["model"])}
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        torch.save(record, f)


def not_a_checkpoint(path: Path, error: BaseException) -> str:
    """Why torch.load refused a file, in this format's terms (torch's own text suggests
    weights_only=False, which is wrong advice for a file that is no checkpoint at all)."""
    if path.stat().st_size == 0:
        return "not a checkpoint: the file is empty"
    if not zipfile.is_zipfile(path):
        return "not a checkpoint: not a file that torch.save wrote"
    first = (str(error).strip().splitlines() or [type(error).__name__])[0]
    return f"not a {FORMAT} checkpoint or a damaged one: {first}"


def read_record(path: str | os.PathLike) -> dict[str, Any]:
    """A record written by save_record, checked for the format tag and the tensors' checksum."""
    path = Path(path)
    try:
        record = torch.load(path, map_location="cpu", weights_only=True)
    except OSError as e:
        raise InputError(path, "checkpoint", f"cannot read: {e}") from e
    except (RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as e:
        raise InputError(path, "checkpoint", not_a_checkpoint(path, e)) from e
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise InputError(path, "format", f"not a {FORMAT} checkpoint")
    for key in ("config", "vocab", "class_names", "model", "step"):
        if key not in record:
            raise InputError(path, key, "missing from checkpoint")
    check_checksum(record, path)
    return record


def model_from_record(record: dict[str, Any], source: str | os.PathLike = "<record>") -> VisuomotorRetinaNet:
    """Build the model of a record and load its weights (no pretrained backbone file needed)."""
    try:
        config = ModelConfig.from_dict(record["config"])
    except (TypeError, ValueError) as e:
        raise InputError(source, "config", str(e)) from e
    if list(config.class_names) != list(record["class_names"]):
        raise InputError(source, "class_names", "differ from the config's class order")
    words = record["vocab"]
    if len(words) != config.vocab_size:
        raise InputError(source, "vocab", f"{len(words)} words but config.vocab_size={config.vocab_size}")
    tokenizer = Tokenizer(words[2:])
    if tokenizer.itos != list(words):
        raise InputError(source, "vocab", "does not start with <pad>, <unk>")
    model = build_model(config)
    try:
        model.load_state_dict(record["model"], strict=True)
    except RuntimeError as e:
        raise InputError(source, "model", f"weights do not fit the config: {e}") from e
    model.config = config
    model.tokenizer = tokenizer
    model.step = int(record["step"])
    # {"names": [...], "lower": [...], "upper": [...]} (radians) when training knew them, else None
    model.joint_limits = record.get("joints")
    return model


def load(checkpoint: str | os.PathLike, device: str | torch.device = "cpu") -> VisuomotorRetinaNet:
    """A ready model in eval mode from a model file (or a folder holding model.pt), with
    `.tokenizer` (the training vocabulary), `.class_names` (label index order), `.config`,
    `.step` and `.joint_limits` (names, lower, upper of the predicted joints) attached."""
    path = Path(checkpoint)
    if path.is_dir():
        path = path / MODEL_FILE
    model = model_from_record(read_record(path), path)
    return model.to(device).eval()


def encode(tokenizer: Tokenizer, sentences: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
    """Token ids [B, L] padded with 0 and the mask (True at real tokens) for sentences."""
    ids = [tokenizer.encode(s) for s in sentences]
    if any(len(i) == 0 for i in ids):
        raise ValueError("an empty sentence cannot be encoded")
    length = max(len(i) for i in ids)
    tokens = torch.zeros(len(ids), length, dtype=torch.long)
    for row, i in enumerate(ids):
        tokens[row, : len(i)] = torch.tensor(i)
    return tokens, tokens != 0
