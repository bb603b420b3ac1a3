"""The shards section of params.yaml and the hash of every param a shard's content depends on."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from core.params import ParamsError

# The params sections that determine a shard's content (everything upstream of training).
# The params this stage reads (also its DVC params): their hash goes into the shard metadata.
# Upstream params reach the shards through the upstream outputs, which DVC tracks as deps.
STAGE = "shards"  # the logger's name and a key of the shuffle's random stream

HASHED_PARAMS = ("seed", "subset", "backgrounds.ids", "ik.target", "render.noise", "shards")


@dataclass(frozen=True)
class ShardParams:
    rows_per_file: int
    row_group_size: int
    shuffle: bool
    min_target_visible: float
    compression: str

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> ShardParams:
        """The `shards` section of params.yaml, checked."""
        sec = params["shards"]
        p = cls(
            rows_per_file=int(sec["rows_per_file"]),
            row_group_size=int(sec["row_group_size"]),
            shuffle=bool(sec["shuffle"]),
            min_target_visible=float(sec["min_target_visible"]),
            compression=str(sec["compression"]),
        )
        if p.row_group_size > p.rows_per_file:
            raise ParamsError(
                "shards.row_group_size", f"{p.row_group_size}: expected <= shards.rows_per_file ({p.rows_per_file})"
            )
        return p


def params_hash(params: Mapping[str, Any]) -> str:
    """SHA-256 (hex, first 16) of the params this stage reads, canonical JSON."""
    sub = {}
    for key in HASHED_PARAMS:
        node: Any = params
        for part in key.split("."):
            node = node.get(part) if isinstance(node, Mapping) else None
        sub[key] = node
    text = json.dumps(sub, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
