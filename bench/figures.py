"""A bench's figures as JSON beside what it prints: reports/bench/<name>.json by default."""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from core.files import write_json

ROOT = Path(__file__).resolve().parents[1]
REPORT_DIR = ROOT / "reports" / "bench"


def context() -> dict[str, Any]:
    """Where and when a figure was measured: command line, UTC time, host and its CPU count."""
    return {
        "argv": list(sys.argv),
        "utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
    }


def write_figures(name: str, figures: dict[str, Any], path: str | os.PathLike | None = None) -> Path:
    """Write {"bench": name, "context": context(), "figures": figures} to `path` (default
    reports/bench/<name>.json) atomically; numpy scalars and arrays become plain JSON. Returns the path."""
    out = Path(path) if path is not None else REPORT_DIR / f"{name}.json"
    write_json(out, {"bench": name, "context": context(), "figures": figures})
    return out


def run_cli(main: Callable[[], None]) -> int:
    """Run a bench's main: an InputError (a missing or unreadable checkpoint, shards) becomes one
    line on stderr naming the file, the item and the reason, and exit status 1, not a traceback."""
    from core.errors import InputError

    try:
        main()
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0
