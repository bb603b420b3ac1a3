"""The workspace's pipeline paths as dvc.yaml passes them to each stage (its `cmd` options): the
one definition that tools and benchmarks read when they run a stage's code on the workspace."""

from __future__ import annotations

import shlex
from pathlib import Path

import yaml

from core.errors import InputError

DVC_YAML = Path("dvc.yaml")


def stage_command(stage: str, dvc_yaml: Path = DVC_YAML) -> list[str]:
    """The words of `stage`'s command in dvc.yaml (a foreach stage's `${item}` left as it is)."""
    try:
        spec = yaml.safe_load(dvc_yaml.read_text())["stages"][stage]
        return shlex.split(spec.get("do", spec)["cmd"])
    except (OSError, KeyError, TypeError, yaml.YAMLError) as e:
        raise InputError(dvc_yaml, f"stage {stage!r}", f"cannot be read: {e}") from e


def stage_paths(stage: str, dvc_yaml: Path = DVC_YAML) -> dict[str, Path]:
    """The `--name PATH` options of `stage`'s command as {name: PATH} (dashes as underscores)."""
    words = stage_command(stage, dvc_yaml)
    paths = {}
    for option, value in zip(words, words[1:], strict=False):
        if option.startswith("--") and not value.startswith("--") and "${" not in value:
            paths[option[2:].replace("-", "_")] = Path(value)
    return paths
