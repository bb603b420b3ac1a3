"""The learning study's recipes: each params.yaml with a few overrides as dotted keys (`RECIPES`:
name -> what changes, overrides), and `apply_overrides` that sets them."""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

from core.errors import InputError

SHORT_EVAL = {"evaluate.max_samples": 600, "evaluate.train_samples": 300}  # the short probes' evaluation
# Recipes recorded before the class prior and mode decoding (issue 19, second session) keep them off
NO_REFIT = {"train.refit.steps": 0, "train.refit.support": False}  # the runs recorded before train.refit
# the head of the runs recorded before the class prior (and so before level_features and the refit)
PRE_PRIOR: dict[str, Any] = {
    "train.visuomotor.class_prior": False,
    "train.visuomotor.decode": "mean",
    "train.visuomotor.level_features": False,
    "train.visuomotor.sentence_levels": False,
    **NO_REFIT,
}
# The CPU profile before issue 19 (landed at ef8b601): the whole image at 496 x 272, P3-P7 with the
# paper's anchors scaled, FPN 128, 4-layer heads, batch 2, the grounded head regressing the joints.
CPU_V1: dict[str, Any] = {
    "train.frame": "image",
    "train.crop_outline": False,  # the outline is the board crop's
    "train.input_size": [496, 272],
    "train.pyramid_levels": 5,
    "train.head_depth": 4,
    "train.fpn_channels": 128,
    "train.batch_size": 2,
    "train.iterations": 3600,
    "train.width": 64,  # torchvision's ResNet (params.yaml is 32 wide since cpu-profile-v10)
    "train.anchors.sizes": [30, 53, 90, 100, 150],
    "train.anchors.ratios": [0.5, 1.0, 1.5],
    "train.anchors.scales": [1.0, 1.26, 1.587],
    "train.anchors.scale_with_input": True,
    "train.optimizer.lr": 2.0e-4,
    "train.warmup": 200,
    "train.visuomotor.reach": "regress",
    "train.visuomotor.level_features": False,
    **PRE_PRIOR,
}
# name -> (what changes against params.yaml, overrides as dotted keys)
# Issue 19's candidates, each the board crop + cell head at ~10 minutes of training here
R18_384: dict[str, Any] = {
    "train.backbone": "resnet18",
    "train.input_size": [384, 224],
    "train.fpn_channels": 96,
    "train.head_depth": 2,
    "train.anchors.sizes": [12, 24, 48],
    **PRE_PRIOR,
}
R10_320: dict[str, Any] = {
    "train.backbone": "resnet10",
    "train.input_size": [320, 192],
    "train.fpn_channels": 64,
    "train.head_depth": 2,
    "train.anchors.sizes": [10, 20, 40],
    **PRE_PRIOR,
}
R10_320_PRIOR_SHORT: dict[str, Any] = {
    **R10_320,
    "train.visuomotor.class_prior": True,
    "train.visuomotor.decode": "mode",
    "train.iterations": 750,
    "train.warmup": 50,
    "train.visuomotor.replay_batch": 64,
    **SHORT_EVAL,
}
# the paper's visuomotor head: visual + semantic nodes of every anchor, a 900-900 sigmoid MLP regressing the joints
PAPER_HEAD: dict[str, Any] = {
    "train.visuomotor.fusion": "paper",
    "train.visuomotor.reach": "regress",
    "train.visuomotor.level_features": False,
    "train.visuomotor.camera": False,
    "train.visuomotor.hidden": [900, 900],
    "train.loss.ground": 0.0,
}
RECORDED: dict[str, tuple[str, dict[str, Any]]] = {
    "r18-384-short": (
        "board crop 384 x 224, resnet18, FPN 96, 2-layer heads, P3-P5, batch 8, cell head; 330 iterations (~10 min)",
        {**R18_384, "train.iterations": 330, "train.warmup": 50, "train.visuomotor.replay_batch": 64, **SHORT_EVAL},
    ),
    "r10-320-regress-short": (
        "r10-320-short with the grounded head regressing the joints (reach: regress) instead of the cell head",
        {
            **R10_320,
            "train.visuomotor.reach": "regress",
            "train.visuomotor.level_features": False,
            "train.iterations": 750,
            "train.warmup": 50,
            **SHORT_EVAL,
        },
    ),
    "r10-320-paper-head-short": (
        "r10-320-short with the paper's visuomotor head (visual + semantic nodes, 900-900 sigmoid MLP, "
        "no grounding, no camera)",
        {
            **R10_320,
            **PAPER_HEAD,
            "train.iterations": 750,
            "train.warmup": 50,
            **SHORT_EVAL,
        },
    ),
    "r10-320-short": (
        "board crop 320 x 192, resnet10, FPN 64, 2-layer heads, P3-P5, batch 8, cell head; 750 iterations (~10 min)",
        {**R10_320, "train.iterations": 750, "train.warmup": 50, "train.visuomotor.replay_batch": 64, **SHORT_EVAL},
    ),
    "r10-320-prior-short": (
        "r10-320-short with the class prior in the grounding and mode decoding (params.yaml's head)",
        R10_320_PRIOR_SHORT,
    ),
    "r10-320-level-short": (
        "r10-320-prior-short with level_features (per-level logits of the cell head from the attended "
        "image features: how high the target stands)",
        {**R10_320_PRIOR_SHORT, "train.visuomotor.level_features": True},
    ),
    "level-features": (
        "params.yaml's recipe with level_features, the full budget (r10-320-level-short's change; a short "
        "run's cell MLP sees 48k replay rows against the full run's 922k); no cell refit",
        {"train.visuomotor.level_features": True, **NO_REFIT},
    ),
    "level-features-seed1": (
        "level-features with train.seed 1: the second seed of the winner (beside params-seed1, the "
        "baseline's second seed); no cell refit",
        {"train.visuomotor.level_features": True, "train.seed": 1, **NO_REFIT},
    ),
    "refit-seed1": (
        "params.yaml's recipe (level_features + the cell refit, cpu-profile-v4) with train.seed 1: the "
        "second seed of the winner",
        {"train.seed": 1},
    ),
    "cpu-v1": ("the CPU profile before issue 19 (whole image, batch 2, regression head)", CPU_V1),
    "params-seed1": (
        "cpu-profile-v3's recipe (no level_features, no cell refit) with train.seed 1 (initial weights, "
        "sample order, dropout): beside that run (seed 0), the spread of two seeds",
        {"train.seed": 1, "train.visuomotor.level_features": False, **NO_REFIT},
    ),
    "grounded-camera-1000": (
        "the CPU profile before issue 19 (cpu-v1), 1000 iterations (13 min)",
        {**CPU_V1, "train.iterations": 1000, "train.warmup": 100, **SHORT_EVAL},
    ),
    "grounded-camera-short": (
        "cpu-v1 (grounded fusion + camera), 300 iterations",
        {**CPU_V1, "train.iterations": 300, "train.warmup": 60, **SHORT_EVAL},
    ),
    "grounded-nocamera-short": (
        "cpu-v1's grounded fusion without the camera input, 300 iterations",
        {**CPU_V1, "train.iterations": 300, "train.warmup": 60, "train.visuomotor.camera": False, **SHORT_EVAL},
    ),
    "pooled-paper-head-short": (
        "the paper's visuomotor head (visual + semantic nodes, 900-900 sigmoid MLP, pyramid "
        "pooled) with cpu-v1's backbone and optimiser, 300 iterations",
        {
            **CPU_V1,
            "train.iterations": 300,
            "train.warmup": 60,
            "train.visuomotor.fusion": "pooled",
            "train.visuomotor.camera": False,
            "train.visuomotor.hidden": [900, 900],
            "train.loss.ground": 0.0,
            **SHORT_EVAL,
        },
    ),
    "paper-recipe-short": (
        "the paper's optimisation (Adam 1e-5, batch 1, BN, plateau, anchors not scaled, "
        "paper head pooled) at cpu-v1's size, 300 iterations",
        {
            **CPU_V1,
            "train.iterations": 300,
            "train.batch_size": 1,
            "train.norm": "auto",
            "train.optimizer": {
                "name": "adam",
                "lr": 1.0e-5,
                "betas": [0.9, 0.999],
                "eps": 1.0e-9,
                "weight_decay": 0.0,
            },
            "train.warmup": 0,
            "train.schedule": "plateau",
            "train.grad_clip": 0.0,
            "train.anchors.scale_with_input": False,
            "train.visuomotor.fusion": "pooled",
            "train.visuomotor.camera": False,
            "train.visuomotor.hidden": [900, 900],
            "train.loss.ground": 0.0,
            "train.smooth_l1_beta": 1.0,
            **SHORT_EVAL,
        },
    ),
}

# Recipes recorded before train.precision (issue 19, sixth session) rerun as recorded: float32
# convolutions, and params.yaml's 3,600 iterations of then where a recipe sets none of its own.
BEFORE_PRECISION: dict[str, Any] = {"train.precision": "fp32", "train.iterations": 3600}
# Short probes of the precision (params.yaml's recipe otherwise): the same 750 iterations each
PRECISION_SHORT: dict[str, Any] = {"train.iterations": 750, "train.warmup": 50, **SHORT_EVAL}
# Every recipe recorded before visuomotor.block_levels (issue 19, ninth session) trained without it
BEFORE_BLOCK_LEVELS: dict[str, Any] = {"train.visuomotor.block_levels": False}
RECIPES: dict[str, tuple[str, dict[str, Any]]] = {
    **{name: (what, {**BEFORE_PRECISION, **overrides}) for name, (what, overrides) in RECORDED.items()},
    "fp32-short": (
        "params.yaml's recipe with float32 convolutions, 750 iterations: the control of bf16-short",
        {**PRECISION_SHORT, "train.precision": "fp32"},
    ),
    "bf16-short": (
        "params.yaml's recipe with the backbone, FPN and detection heads in bfloat16 autocast, 750 iterations",
        {**PRECISION_SHORT, "train.precision": "bf16"},
    ),
    "bf16-b16-short": (
        "bf16-short with batch 16 at about its wall time (400 iterations, 6,400 images): fewer, larger steps",
        {
            **PRECISION_SHORT,
            "train.precision": "bf16",
            "train.batch_size": 16,
            "train.iterations": 400,
            "train.warmup": 27,
        },
    ),
    "paper-head": (
        "params.yaml's recipe with the paper's visuomotor head (visual + semantic nodes of every anchor, "
        "900-900 sigmoid MLP regressing the joints, no grounding, no camera) at the winner's budget",
        PAPER_HEAD,
    ),
    "fit500": (
        "params.yaml's recipe on the first 500 training samples only (the fitting milestone; reach etc. of "
        "the `train` columns are on those 500)",
        {"train.samples": 500},
    ),
    "fit500-short": (
        "fit500 for 1,500 iterations (24 passes over the 500 samples): the fitting milestone as a shorter run; "
        "images decoded in the training process (workers 0), as a loader worker started for each 62-step "
        "epoch would double the wall time",
        {"train.samples": 500, "train.iterations": 1500, "train.workers": 0},
    ),
    "seed1": (
        "params.yaml's recipe with train.seed 1: the second seed of the winner",
        {"train.seed": 1},
    ),
}
RECIPES = {name: (what, {**BEFORE_BLOCK_LEVELS, **overrides}) for name, (what, overrides) in RECIPES.items()}
RECIPES["block-levels-seed1"] = (
    "params.yaml's recipe (cpu-profile-v6: block_levels) with train.seed 1: the second seed of the winner",
    {"train.seed": 1},
)
# Issue 19, tenth session: a smaller crop, against params.yaml's recipe at 750 iterations each
IN256: dict[str, Any] = {"train.input_size": [256, 160], "train.anchors.sizes": [8, 16, 32]}
RECIPES["v6-short"] = (
    "params.yaml's recipe (cpu-profile-v6), 750 iterations: the control of in256-short",
    PRECISION_SHORT,
)
RECIPES["in256-short"] = (
    "v6-short with a 256 x 160 crop (0.67 x the pixels; anchors 8-16-32 px, scaled with it), 750 iterations",
    {**PRECISION_SHORT, **IN256},
)
# Every recipe recorded before visuomotor.sentence_levels (issue 19, twelfth session) trained without it
BEFORE_SENTENCE_LEVELS: dict[str, Any] = {"train.visuomotor.sentence_levels": False}
RECIPES = {name: (what, {**BEFORE_SENTENCE_LEVELS, **overrides}) for name, (what, overrides) in RECIPES.items()}
RECIPES["sentence-levels-seed1"] = (
    "params.yaml's recipe (cpu-profile-v7: sentence_levels) with train.seed 1: the second seed of the winner",
    {"train.seed": 1},
)
# Issue 19, thirteenth session (params.yaml keeps both off; the recipes before them trained without them)
RECIPES["sentence-levels-alone"] = (
    "params.yaml's recipe (cpu-profile-v7) with visuomotor.sentence_levels_alone: the sentence's level logits "
    "also learn the target's level alone (run through dvc repro)",
    {"train.visuomotor.sentence_levels_alone": True},
)
RECIPES["crop-outline"] = (
    "params.yaml's recipe (cpu-profile-v7) with train.crop_outline: the crops grey outside the board region's outline",
    {"train.crop_outline": True},
)

# Issue 19, fourteenth session (params.yaml keeps it off): the training crops' jitter
RECIPES["crop-jitter"] = (
    "params.yaml's recipe (cpu-profile-v7) with train.crop_jitter scale 0.15, shift 0.075: each training crop's "
    "box scaled by up to 1.15 either way and shifted by up to 7.5 % of its size, the camera input with it "
    "(run through dvc repro)",
    {"train.crop_jitter": {"scale": 0.15, "shift": 0.075}},
)
RECIPES["crop-jitter-scale"] = (
    "crop-jitter without the shift: the crop's scale alone moves, the region stays centred",
    {"train.crop_jitter": {"scale": 0.15, "shift": 0.0}},
)
RECIPES["crop-jitter-shift"] = (
    "crop-jitter without the scale: the crop's box moves by up to 7.5 % of its size, its scale stays "
    "(the two jittered runs lost mAP; is crop-jitter's wrong-object gain the shift's?)",
    {"train.crop_jitter": {"scale": 0.0, "shift": 0.075}},
)
RECIPES["crop-jitter-shift-seed1"] = (
    "crop-jitter-shift with train.seed 1: its second seed (wrong object 0.220 against v7's 0.265 / 0.275)",
    {"train.crop_jitter": {"scale": 0.0, "shift": 0.075}, "train.seed": 1},
)
RECIPES["v7-fp32"] = (
    "params.yaml's recipe (cpu-profile-v7) with train.precision fp32: the precision control of the runs on "
    "an AVX2-only CPU (v7's two seeds trained in bf16, crop-jitter-scale and crop-jitter-shift in fp32)",
    {"train.precision": "fp32"},
)
RECIPES["v7-fp32-seed1"] = (
    "v7-fp32 with train.seed 1: the precision control's second seed (v7-fp32 0.31 x against v7's bf16 "
    "seeds 0.37 / 0.37; is the difference float32's?)",
    {"train.precision": "fp32", "train.seed": 1},
)

# Every recipe recorded before params.yaml took crop-jitter-shift's shift (cpu-profile-v8, issue 19, seventeenth
# session) trained with its crops centred
BEFORE_CROP_SHIFT: dict[str, Any] = {"train.crop_jitter": {"scale": 0.0, "shift": 0.0}}
RECIPES = {name: (what, {**BEFORE_CROP_SHIFT, **overrides}) for name, (what, overrides) in RECIPES.items()}

# Recipes of params.yaml as cpu-profile-v8 has it (the shift included)
RECIPES["v8-seed2"] = (
    "params.yaml's recipe (cpu-profile-v8) with train.seed 2: its third seed (wrong object 0.220 / 0.271 on "
    "seeds 0 / 1, the target 0.25)",
    {"train.seed": 2},
)

# Every recipe recorded before visuomotor.on_board (issue 19, twentieth session) attended over every
# anchor at inference, those beside the board included
BEFORE_ON_BOARD: dict[str, Any] = {"train.visuomotor.on_board": False}
RECIPES = {name: (what, {**BEFORE_ON_BOARD, **overrides}) for name, (what, overrides) in RECIPES.items()}

# Recipes of params.yaml as cpu-profile-v9 has it (v8 + visuomotor.on_board, an inference option: its
# training is v8's; `python -m bench.on_board` evaluates any checkpoint both ways)
RECIPES["v9-seed1"] = (
    "params.yaml's recipe (cpu-profile-v9) with train.seed 1: its second seed",
    {"train.seed": 1},
)

# Issue 19, twenty-first session: fewer FLOPs a step, against params.yaml at 750 iterations each
RECIPES["v9-short"] = (
    "params.yaml's recipe (cpu-profile-v9), 750 iterations: the control of patch-stem-short",
    PRECISION_SHORT,
)
RECIPES["patch-stem-short"] = (
    "v9-short with train.stem patch: one 4 x 4 stride-4 convolution for the 7 x 7 stride-2 one and the max-pool",
    {**PRECISION_SHORT, "train.stem": "patch"},
)
RECIPES["patch-depth1-short"] = (
    "patch-stem-short with train.head_depth 1: one conv layer before each detection head's output",
    {**PRECISION_SHORT, "train.stem": "patch", "train.head_depth": 1},
)
RECIPES["patch-stem"] = (
    "params.yaml's recipe (cpu-profile-v9) with train.stem patch at the full budget (patch-stem-short: neutral)",
    {"train.stem": "patch"},
)

# Issue 19, twenty-third session: a narrower ResNet (train.width) for about (width / 64) ** 2 of the
# backbone's multiply-adds, judged at the full budget (a 750-iteration run hid the patch stem's mAP cost)
RECIPES["width32"] = (
    "params.yaml with train.width 32: the ResNet's stages 32 / 64 / 128 / 256 channels wide "
    "(torchvision's 64 / 128 / 256 / 512)",
    {"train.width": 32},
)
RECIPES["width32-6600"] = (
    "width32 at 6,600 iterations (52,800 images, 1.76 epochs): the time width32 saves spent on more data, "
    "within the 60-minute training budget on the AVX2-only EPYC",
    {"train.width": 32, "train.iterations": 6600},
)
RECIPES["width48"] = (
    "params.yaml with train.width 48: the ResNet's stages 48 / 96 / 192 / 384 channels wide",
    {"train.width": 48},
)

# Every recipe recorded before params.yaml took train.width 32 at 6,600 iterations (cpu-profile-v10, issue 19,
# twenty-third session) trained torchvision's width for 5,400 iterations, where it sets neither of its own
BEFORE_WIDTH: dict[str, Any] = {"train.width": 64, "train.iterations": 5400}
RECIPES = {name: (what, {**BEFORE_WIDTH, **overrides}) for name, (what, overrides) in RECIPES.items()}

# Recipes of params.yaml as cpu-profile-v10 has it (train.width 32, 6,600 iterations)
RECIPES["v10-seed1"] = (
    "params.yaml's recipe (cpu-profile-v10) with train.seed 1: its second seed",
    {"train.seed": 1},
)
RECIPES["v10-depth1"] = (
    "params.yaml's recipe (cpu-profile-v10) with train.head_depth 1 (one conv layer before each detection "
    "head's output: about 1/10 of the step on the AVX2 EPYC) and the time it saves spent on 7,200 iterations",
    {"train.head_depth": 1, "train.iterations": 7200},
)

RECIPES["v10-bf16-seed1"] = (
    "params.yaml's recipe (cpu-profile-v10) with train.seed 1 and train.precision bf16: the second seed of "
    "what `precision: auto` trains on a CPU with AVX512_BF16 (v10-seed1 ran in float32 on an AVX2-only CPU)",
    {"train.seed": 1, "train.precision": "bf16"},
)

RECIPES["v10-bf16-seed2"] = (
    "params.yaml's recipe (cpu-profile-v10) with train.seed 2 and train.precision bf16: the third bf16 seed, "
    "for the detector's spread (mAP 0.549 / 0.497 on seeds 0 / 1)",
    {"train.seed": 2, "train.precision": "bf16"},
)

# Issue 19, thirty-first session: two levers of v10's step. The sentences padded to their batch's longest
# (the same encodings of the real tokens: params.yaml's since cpu-profile-v11) and one conv tower for both
# detection heads (half the heads' tower convolutions; it cost the detector at 750 iterations)
LONGEST: dict[str, Any] = {"train.language.padding": "longest"}
SHARED_TOWER: dict[str, Any] = {"train.head_tower": "shared"}
RECIPES["v10-short"] = (
    "params.yaml's recipe as cpu-profile-v10 (every sentence padded to 64 tokens), 750 iterations: the control "
    "of shared-longest-short",
    PRECISION_SHORT,
)
RECIPES["shared-longest-short"] = (
    "v10-short with train.language.padding longest (each batch's sentences padded to its longest, not to 64 "
    "tokens) and train.head_tower shared (one conv tower for the classification and box heads)",
    {**PRECISION_SHORT, **LONGEST, **SHARED_TOWER},
)
# Every recipe above padded each sentence to 64 tokens (train.language.padding fixed)
RECIPES = {
    name: (what, {"train.language.padding": "fixed", **overrides}) for name, (what, overrides) in RECIPES.items()
}

# Recipes of params.yaml as cpu-profile-v11 has it (v10 with train.language.padding longest)
RECIPES["v11"] = ("params.yaml's recipe as cpu-profile-v11: the baseline of v12's two levers", {})
RECIPES["v11-seed1"] = ("params.yaml's recipe (cpu-profile-v11) with train.seed 1: its second seed", {"train.seed": 1})
RECIPES["shared-tower"] = (
    "params.yaml's recipe (cpu-profile-v11) with train.head_tower shared: one conv tower for both detection heads",
    SHARED_TOWER,
)
# Every recipe above autocast the detector's convolutions only and took torchvision's focal loss
RECIPES = {
    name: (what, {"train.precision_scope": "detector", "train.focal_loss": "torchvision", **overrides})
    for name, (what, overrides) in RECIPES.items()
}

# Recipes of params.yaml as cpu-profile-v12 has it (v11 with the grounding tower in bf16 and the
# batch's focal loss at once, softplus by log)
RECIPES["v12-short"] = ("params.yaml's recipe (cpu-profile-v12), 750 iterations: beside v10-short", PRECISION_SHORT)
RECIPES["v12-seed1"] = ("params.yaml's recipe (cpu-profile-v12) with train.seed 1: its second seed", {"train.seed": 1})
RECIPES["v12-focal-only"] = (
    "params.yaml's recipe (cpu-profile-v12) with train.precision_scope detector: the batched focal loss alone",
    {"train.precision_scope": "detector"},
)
RECIPES["v12-tower-only"] = (
    "params.yaml's recipe (cpu-profile-v12) with train.focal_loss torchvision: the grounding tower in bf16 alone",
    {"train.focal_loss": "torchvision"},
)


def apply_overrides(params: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """A deep copy of params with dotted keys set (every key must exist, so a typo fails)."""
    out = copy.deepcopy(dict(params))
    for key, value in overrides.items():
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise InputError("params.yaml", key, f"no section {p!r}")
            node = node[p]
        if parts[-1] not in node:
            raise InputError("params.yaml", key, "no such key")
        node[parts[-1]] = copy.deepcopy(value)
    return out
