"""The studies' runs: Fig. 9's loss combinations, Table II's backbones and the paper's profile,
one `ExpSpec` (name, `-S` overrides) per (row, seed)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from core.errors import InputError

STAGE = "experiments"  # the tool's log prefix: `[experiments] ...`

# Fig. 9's rows in the paper's order: (row key, label, loss weights reg, cls, vis).
ABLATION_ROWS: tuple[tuple[str, str, tuple[float, float, float]], ...] = (
    ("cls-only", "classification only", (0.0, 1.0, 1.0)),
    ("none", "no auxiliary task", (0.0, 0.0, 1.0)),
    ("both", "classification + regression", (1.0, 1.0, 1.0)),
    ("reg-only", "regression only", (1.0, 0.0, 1.0)),
)
# Our backbones (model.network) and the paper's Table II row each corresponds to, if any. The
# paper's MobileNets are v1 at 128/160/224 px ImageNet weights, which torchvision does not have.
BACKBONES: tuple[tuple[str, str | None], ...] = (
    ("mobilenet_v3_small", None),
    ("mobilenet_v3_large", None),
    ("mobilenet_v2", None),
    ("densenet121", "Densenet121"),
    ("resnet50", "Resnet50"),
    ("resnet101", "Resnet101"),
    ("resnet152", "Resnet152"),
)
STUDY_PREFIX = {"ablation": "abl", "backbones": "bb", "paper": "paper"}
# Keys each study sets itself (an extra -S on them is an error) and defaults extras may replace.
FIXED_KEYS = {
    "ablation": ("train.loss.reg", "train.loss.cls", "train.loss.vis", "train.seed"),
    "backbones": ("train.backbone", "train.loss.reg", "train.loss.cls", "train.loss.vis", "train.seed"),
    "paper": ("train.seed",),
}
# The paper's configuration (specs/paper.md) as overrides of params.yaml's CPU profile.
PAPER_PROFILE: dict[str, str] = {
    "train.backbone": "resnet152",
    "train.norm": "auto",
    "train.fpn_channels": "256",
    "train.input_size": "[990,540]",
    "train.iterations": "32000",
    "train.batch_size": "1",
    "train.precision": "fp32",
    "train.optimizer.name": "adam",
    "train.optimizer.lr": "1e-05",
    "train.optimizer.eps": "1e-09",
    "train.optimizer.weight_decay": "0",
    "train.warmup": "0",
    "train.schedule": "plateau",
    "train.grad_clip": "0",
    "train.plateau_every": "1000",
    "train.checkpoint_every": "1000",
    "train.log_every": "100",
    "train.workers": "2",
    "train.anchors.scale_with_input": "false",
    "train.anchors.sizes": "[30,53,90,100,150]",
    "train.anchors.ratios": "[0.5,1.0,1.5]",
    "train.anchors.scales": "[1.0,1.26,1.587]",
    "train.pyramid_levels": "5",
    "train.head_depth": "4",
    "train.frame": "image",
    "train.crop_outline": "false",  # the outline is the board crop's
    "train.crop_jitter.scale": "0",  # so is the jitter
    "train.crop_jitter.shift": "0",
    "train.visuomotor.fusion": "paper",
    "train.language.padding": "fixed",  # the paper's head reads every token position
    "train.precision_scope": "detector",  # the paper's head has no grounding tower
    "train.focal_loss": "torchvision",  # the paper's RetinaNet's loss as torchvision computes it
    "train.visuomotor.reach": "regress",
    "train.visuomotor.level_features": "false",  # per-level logits belong to the cell head
    "train.visuomotor.block_levels": "false",
    "train.visuomotor.sentence_levels": "false",
    "train.visuomotor.sentence_levels_alone": "false",
    "train.visuomotor.camera": "false",
    "train.visuomotor.hidden": "[900,900]",
    "train.loss.reg": "1",
    "train.loss.cls": "1",
    "train.loss.vis": "1",
    "train.loss.ground": "0",
    "evaluate.max_samples": "0",
    "evaluate.train_samples": "0",
}
PROFILES = ("paper", "cpu")
# The paper trained its detectors for 50k iterations (SGD; our train stage has Adam only).
STUDY_DEFAULTS = {"ablation": {}, "backbones": {"train.iterations": "50000"}, "paper": {}}
DEFAULT_SEEDS = (0, 1, 2)


@dataclass(frozen=True)
class ExpSpec:
    """One queued experiment: its name, its study row and seed, and its `-S` overrides."""

    name: str
    study: str
    row: str
    seed: int
    overrides: tuple[str, ...]


def plain_number(v: Any) -> str:
    """A value as `-S` and the tables write it: a whole float without its `.0`."""
    return str(int(v)) if isinstance(v, float) and v.is_integer() else str(v)


def parse_overrides(extra: Sequence[str], study: str) -> dict[str, str]:
    """`key=value` strings -> dict; a key the study sets itself is an error."""
    out: dict[str, str] = {}
    for kv in extra:
        key, sep, value = kv.partition("=")
        if not sep or not key:
            raise InputError("command line", f"-S {kv}", "expected key=value")
        if key in FIXED_KEYS[study]:
            raise InputError("command line", f"-S {kv}", f"the {study} study sets {key} itself")
        out[key] = value
    return out


def _specs(
    study: str,
    rows: Iterable[tuple[str, dict[str, Any]]],
    seeds: Sequence[int],
    extra: Sequence[str],
    profile: str = "paper",
) -> list[ExpSpec]:
    if not seeds:
        raise InputError("command line", "--seeds", "no seeds given")
    if len(set(seeds)) != len(seeds):
        raise InputError("command line", "--seeds", f"repeated seeds in {list(seeds)}")
    if profile not in PROFILES:
        raise InputError("command line", "--profile", f"{profile!r}: expected one of {PROFILES}")
    base = {k: v for k, v in PAPER_PROFILE.items() if k not in FIXED_KEYS[study]} if profile == "paper" else {}
    merged = {**base, **STUDY_DEFAULTS[study], **parse_overrides(extra, study)}
    specs = []
    for row, sets in rows:
        for seed in seeds:
            kv = {**merged, **{k: plain_number(v) for k, v in sets.items()}, "train.seed": str(seed)}
            specs.append(
                ExpSpec(
                    f"{STUDY_PREFIX[study]}-{row}-s{seed}",
                    study,
                    row,
                    int(seed),
                    tuple(f"{k}={v}" for k, v in kv.items()),
                )
            )
    return specs


def ablation_specs(
    seeds: Sequence[int] = DEFAULT_SEEDS, extra: Sequence[str] = (), profile: str = "paper"
) -> list[ExpSpec]:
    """The four loss combinations x seeds; every weight set explicitly (vis always 1)."""
    rows = [
        (key, {"train.loss.reg": w[0], "train.loss.cls": w[1], "train.loss.vis": w[2]}) for key, _, w in ABLATION_ROWS
    ]
    return _specs("ablation", rows, seeds, extra, profile)


def paper_specs(seeds: Sequence[int] = (0,), extra: Sequence[str] = ()) -> list[ExpSpec]:
    """The paper's configuration (PAPER_PROFILE), one run per seed."""
    return _specs("paper", [("run", {})], seeds, extra, "paper")


def backbone_specs(
    seeds: Sequence[int] = DEFAULT_SEEDS,
    backbones: Sequence[str] | None = None,
    extra: Sequence[str] = (),
    profile: str = "paper",
) -> list[ExpSpec]:
    """Detection only (boxes + classes, no visuomotor loss) per backbone x seeds."""
    known = [b for b, _ in BACKBONES]
    chosen = list(backbones) if backbones else known
    for b in chosen:
        if b not in known:
            raise InputError("command line", f"--backbones {b}", f"not one of {known}")
    rows = [(b, {"train.backbone": b, "train.loss.reg": 1, "train.loss.cls": 1, "train.loss.vis": 0}) for b in chosen]
    return _specs("backbones", rows, seeds, extra, profile)
