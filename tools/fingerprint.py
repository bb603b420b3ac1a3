"""Fingerprint a pipeline run: the SHA-256 of every file the stages wrote (data/, models/,
metrics/, reports/), so two runs, or two versions of the code, can be compared byte for byte.

    python -m tools.fingerprint              # prints the fingerprint of this workspace
    python -m tools.fingerprint --out F      # ... and writes it as JSON to F
    python -m tools.fingerprint --compare F  # exits 1 and names every file that differs from F
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

OUTPUT_FOLDERS = ("data", "models", "metrics", "reports")


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def fingerprint(root: Path, folders: tuple[str, ...] = OUTPUT_FOLDERS) -> dict[str, str]:
    """Relative path -> SHA-256 of every file under `folders` of `root` (DVC's own files and
    the hand-made reports/bench figures, which no stage writes, left out)."""
    out: dict[str, str] = {}
    for folder in folders:
        base = root / folder
        if not base.is_dir():
            continue
        for path in sorted(p for p in base.rglob("*") if p.is_file()):
            rel = path.relative_to(root).as_posix()
            if path.name == ".gitignore" or rel.startswith("reports/bench/"):
                continue
            out[rel] = file_digest(path)
    return out


def differences(expected: dict[str, str], actual: dict[str, str]) -> list[str]:
    """One line per file that is missing, new or different."""
    lines = []
    for rel in sorted(expected.keys() | actual.keys()):
        if rel not in actual:
            lines.append(f"missing: {rel}")
        elif rel not in expected:
            lines.append(f"new: {rel}")
        elif expected[rel] != actual[rel]:
            lines.append(f"differs: {rel}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path("."))
    parser.add_argument("--out", type=Path)
    parser.add_argument("--compare", type=Path)
    args = parser.parse_args(argv)
    actual = fingerprint(args.root)
    if args.out:
        args.out.write_text(json.dumps(actual, indent=1, sort_keys=True) + "\n")
    if args.compare:
        lines = differences(json.loads(args.compare.read_text()), actual)
        print("\n".join(lines) if lines else f"identical: {len(actual)} files")
        return 1 if lines else 0
    print(f"{len(actual)} files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
