"""`dvc exp show --json` read: one `ExpResult` (state, flat params, metrics per file) per experiment."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any


@dataclass
class ExpResult:
    """One experiment of `dvc exp show`: name, state, params (flat keys) and metrics per file."""

    name: str
    rev: str
    state: str
    timestamp: str
    params: dict[str, Any]
    metrics: dict[str, dict[str, Any]] = field(default_factory=dict)


def parse_exp_show(entries: Sequence[Mapping[str, Any]]) -> list[ExpResult]:
    """The experiments (not the baselines or the workspace) of `dvc exp show --json` output."""
    out: list[ExpResult] = []
    for base in entries:
        for exp in base.get("experiments") or []:
            executor = exp.get("executor") or {}
            state = str(executor.get("state") or "success").lower()
            for rev in exp.get("revs") or []:
                data = rev.get("data") or {}
                params: dict[str, Any] = {}
                for src in (data.get("params") or {}).values():
                    params.update(flatten(src.get("data") or {}))
                metrics = {path: (src.get("data") or {}) for path, src in (data.get("metrics") or {}).items()}
                out.append(
                    ExpResult(
                        str(rev.get("name") or exp.get("name") or rev.get("rev", "")[:7]),
                        str(rev.get("rev", "")),
                        state,
                        str(data.get("timestamp") or ""),
                        params,
                        metrics,
                    )
                )
    return out


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{'a': {'b': 1}} -> {'a.b': 1}."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out
