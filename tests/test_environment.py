"""constraints.txt pins the releases a fresh clone installs, since dvc.lock's hashes depend on them."""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Releases whose versions reach the stages' output bytes: the Parquet writers put their own versions
# into every file (pandas, pyarrow), the rest compute, encode or plot what the stages write.
WRITES_BYTES = (
    "numpy",
    "pandas",
    "pyarrow",
    "scipy",
    "opencv-python-headless",
    "pillow",
    "trimesh",
    "pyrender",
    "mujoco",
    "mink",
    "daqp",
    "matplotlib",
    "torch",
    "torchvision",
    "dvclive",
)


def _name(requirement: str) -> str:
    return re.split(r"[<>=!~\[; ]", requirement, maxsplit=1)[0].strip().lower().replace("_", "-")


def pinned() -> dict[str, str]:
    """constraints.txt as {normalised name: version}; every line is `name==version`."""
    out = {}
    for n, line in enumerate((ROOT / "constraints.txt").read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, version = line.partition("==")
        assert sep and version, f"constraints.txt line {n}: {line!r}: expected name==version"
        out[_name(name)] = version.strip()
    return out


def test_every_dependency_of_the_project_is_pinned() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = list(project["dependencies"]) + [r for rs in project["optional-dependencies"].values() for r in rs]
    missing = sorted({_name(r) for r in declared} - set(pinned()))
    assert not missing, f"pyproject.toml declares {missing}, which constraints.txt does not pin"


def test_the_releases_that_reach_the_data_are_the_pinned_ones() -> None:
    pins = pinned()
    wrong = {
        name: (metadata.version(name), pins[name])
        for name in WRITES_BYTES
        if metadata.version(name).split("+")[0] != pins[name].split("+")[0]
    }
    assert not wrong, (
        f"installed (release, pinned): {wrong}; install with `pip install -c constraints.txt -e '.[test]'`, "
        "or dvc.lock's hashes will not be what the stages write"
    )
