"""The model's configuration as one dataclass: backbone, input size, anchors, language encoder,
visuomotor head, loss weights and detection post-processing; round-trips through plain dicts."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, cast

from core.blocks import CLASS_NAMES
from core.crop import BoardRegion

BACKBONES = (
    "resnet10",
    "resnet18",
    "resnet34",
    "resnet50",
    "resnet101",
    "resnet152",
    "mobilenet_v2",
    "mobilenet_v3_large",
    "mobilenet_v3_small",
    "densenet121",
)
FUSIONS = ("paper", "pooled", "grounded")
REACHES = ("regress", "cell")
DECODES = ("mean", "mode")  # the grounded head at inference (model.grounding)
NORMS = ("auto", "batch", "frozen", "group")
ANCHOR_REFERENCE_WIDTH = 990  # image width the paper's anchor sizes were tuned for


@dataclass
class ModelConfig:
    """Everything needed to build the network (and nothing about how it is trained).

    The defaults describe the paper's network for library use (`ModelConfig(vocab_size=...)`);
    the pipeline never falls back on them: `config_from_params` takes every value from params.yaml."""

    backbone: str = "resnet152"
    input_size: tuple[int, int] = (990, 540)  # (width, height): every image is resized to this
    size_divisible: int = 32  # the batched image is padded to a multiple (torchvision's default)
    norm: str = "auto"  # auto: frozen batch norm with pretrained weights, trainable without; group: GroupNorm
    trainable_layers: int = 5  # ResNet stages left trainable (5 = all, as the paper)
    fpn_channels: int = 256
    pyramid_levels: int = 5  # 5: P3-P7 (RetinaNet, the paper); 3: P3-P5 only (small blocks need no P6/P7)
    head_depth: int = 4  # conv layers of the classification and regression heads (RetinaNet: 4)
    crop: bool = False  # the model sees the board crop of each image (core.crop), not the whole image
    crop_margin: float = 0.02  # metres around the board's squared area inside the crop
    class_names: tuple[str, ...] = CLASS_NAMES
    # Anchors: the original implementation's tuned values (paper.md), strides 8..128 (P3-P7).
    anchor_sizes: tuple[float, ...] = (30, 53, 90, 100, 150)
    anchor_ratios: tuple[float, ...] = (0.5, 1.0, 1.5)
    anchor_scales: tuple[float, ...] = (1.0, 1.26, 1.587)
    smooth_l1_beta: float = 1.0 / 9.0  # keras-retinanet's sigma 3 (torchvision's smooth_l1: 1.0)
    # Language encoder (Transformer over token ids; id 0 is padding).
    vocab_size: int = 2
    max_tokens: int = 64
    d_model: int = 128
    heads: int = 4
    layers: int = 2
    ff_dim: int = 256
    dropout: float = 0.1
    # Visuomotor head.
    visual_nodes: int = 4  # values per anchor of the visual-node subnet (like box regression)
    semantic_nodes: int = 4  # dense units per token of the encoded sentence
    hidden: tuple[int, ...] = (900, 900)
    joints: int = 6
    reach: str = "regress"  # grounded: regress the joints with an MLP, or score the target's grid cell
    fusion: str = "paper"  # paper: every anchor's nodes; pooled: pyramid pooled; grounded: model.grounding
    pooled_size: tuple[int, int] = (9, 16)  # (height, width) per level for fusion=pooled
    teacher_forcing: float = 0.5  # grounded: share of training samples whose joints MLP sees the true target box
    feature_dim: int = 0  # grounded: attended visual features beside the box geometry (0 = geometry alone)
    replay: int = 0  # grounded: the MLP also fits boxes of the last N training samples (0 = off)
    replay_batch: int = 64  # rows drawn from that memory per step
    camera: bool = False  # the image's camera (intrinsics, board pose) as an input of the joints
    class_prior: bool = False  # grounded, loss_cls > 0: the attention reads the detector's scores for the named class
    decode: str = "mean"  # grounded, at inference: mean (attention-weighted box, expected joints) or mode (top ones)
    image_size: tuple[int, int] = (990, 540)  # (width, height) of the stored images, where K holds
    squares: int = 8  # board geometry (the crop, the cell head), for the grounded head's camera rays
    square_size: float = 0.03  # board geometry, for the grounded head's camera rays (metres)
    block_size: float = 0.026
    levels: int = 8
    # Loss weights: l1 * SL1(boxes) + l2 * FL(classes) + l3 * MSE(joints); 0 turns a task off.
    loss_reg: float = 1.0
    loss_cls: float = 1.0
    loss_vis: float = 1.0
    loss_ground: float = 0.0  # the grounded head's attention loss (target box); unused by other fusions
    # Detection post-processing (torchvision's RetinaNet defaults).
    score_thresh: float = 0.05
    nms_thresh: float = 0.5
    detections_per_img: int = 300
    topk_candidates: int = 1000

    def __post_init__(self) -> None:
        # Lists from YAML/JSON become tuples so that configs compare and hash alike.
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list):
                setattr(self, f.name, tuple(v))
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the key when a value cannot build a model."""

        def bad(key: str, why: str) -> ValueError:
            return ValueError(f"model config: {key}={getattr(self, key)!r}: {why}")

        if self.backbone not in BACKBONES:
            raise bad("backbone", f"expected one of {BACKBONES}")
        if len(self.input_size) != 2 or min(self.input_size) < 32:
            raise bad("input_size", "expected [width, height], both >= 32")
        if self.size_divisible <= 0 or self.size_divisible % 32:
            raise bad("size_divisible", "must be a positive multiple of 32 (the C5 stride)")
        if self.norm not in NORMS:
            raise bad("norm", f"expected one of {NORMS}")
        if not 0 <= self.trainable_layers <= 5:
            raise bad("trainable_layers", "expected 0..5")
        if self.pyramid_levels not in (3, 5):
            raise bad("pyramid_levels", "expected 3 (P3-P5) or 5 (P3-P7)")
        if len(self.anchor_sizes) != self.pyramid_levels:
            raise bad("anchor_sizes", f"expected {self.pyramid_levels} sizes, one per pyramid level from P3")
        if not 1 <= self.head_depth <= 4:
            raise bad("head_depth", "expected 1..4 conv layers")
        if self.reach not in REACHES:
            raise bad("reach", f"expected one of {REACHES}")
        if self.reach == "cell" and self.fusion != "grounded":
            raise bad("reach", "the cell head scores cells through the grounded head's camera rays: fusion grounded")
        if self.reach == "cell" and not self.camera:
            raise bad("reach", "the cell head needs the camera (visuomotor.camera: true)")
        if self.decode not in DECODES:
            raise bad("decode", f"expected one of {DECODES}")
        if not self.anchor_ratios or not self.anchor_scales:
            raise bad("anchor_ratios", "ratios and scales must be non-empty")
        if len(self.class_names) < 1 or len(set(self.class_names)) != len(self.class_names):
            raise bad("class_names", "expected distinct names")
        if self.d_model % self.heads:
            raise bad("d_model", f"must be divisible by heads={self.heads}")
        if self.vocab_size < 2 or self.max_tokens < 1:
            raise bad("vocab_size", "vocabulary needs <pad> and <unk>; max_tokens >= 1")
        if self.fusion not in FUSIONS:
            raise bad("fusion", f"expected one of {FUSIONS}")
        if len(self.pooled_size) != 2 or min(self.pooled_size) < 1:
            raise bad("pooled_size", "expected [height, width] >= 1")
        if self.replay < 0 or self.replay_batch < 1 or self.feature_dim < 0:
            raise bad("replay", "replay >= 0, replay_batch >= 1, feature_dim >= 0")
        if self.replay and self.feature_dim:
            raise bad("replay", "replay fits the MLP on stored boxes: it needs feature_dim 0")
        if not 0 <= self.teacher_forcing <= 1:
            raise bad("teacher_forcing", "expected a probability in [0, 1]")
        if not self.smooth_l1_beta > 0:
            raise bad("smooth_l1_beta", "must be > 0")
        for key in ("loss_reg", "loss_cls", "loss_vis", "loss_ground"):
            if getattr(self, key) < 0 or not math.isfinite(getattr(self, key)):
                raise bad(key, "loss weights must be finite and >= 0")

    def board_region(self) -> BoardRegion | None:
        """The region the board crop frames (core.crop), or None when the model sees whole images."""
        if not self.crop:
            return None
        return BoardRegion(self.squares * self.square_size, self.levels * self.block_size, self.crop_margin)

    @property
    def uses_class_prior(self) -> bool:
        """class_prior where it applies: the grounded head, and a trained classification head to
        read (a loss ablation with cls 0 trains without it)."""
        return self.class_prior and self.fusion == "grounded" and self.loss_cls > 0

    @property
    def num_cells(self) -> int:
        """Grid cells of the board (squares x squares x levels): the cell head's classes."""
        return self.squares * self.squares * self.levels

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def anchors_per_location(self) -> int:
        return len(self.anchor_ratios) * len(self.anchor_scales)

    @property
    def padded_size(self) -> tuple[int, int]:
        """(height, width) of the batched image the backbone sees."""
        w, h = self.input_size
        d = self.size_divisible
        return (math.ceil(h / d) * d, math.ceil(w / d) * d)

    def level_shapes(self) -> list[tuple[int, int]]:
        """(height, width) of P3..P7: exact strides 8/16/32 on the padded image, then P6 and P7
        by 3x3 stride-2 convolutions with padding 1 (ceil halving)."""
        h, w = self.padded_size
        shapes = [(h // s, w // s) for s in (8, 16, 32)]
        for _ in range(self.pyramid_levels - 3):
            ph, pw = shapes[-1]
            shapes.append(((ph + 1) // 2, (pw + 1) // 2))
        return shapes

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON/YAML-able dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Inverse of to_dict; unknown keys are an error (a typo must not pass silently)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"model config: unknown keys {unknown}")
        return cls(**d)


def config_from_params(
    train: dict[str, Any], vocab_size: int, image_size: tuple[int, int], board: dict[str, Any]
) -> ModelConfig:
    """The model config from params.yaml's `train` section (keys documented there; every one is
    required: params.yaml, not this class's defaults, is the pipeline's one source), the stored
    image size and the board geometry (`backgrounds.board`)."""
    lang, vm, anchors, loss = train["language"], train["visuomotor"], train["anchors"], train["loss"]
    input_size = cast("tuple[int, int]", tuple(int(v) for v in train["input_size"]))
    crop = train["frame"] == "board"
    if crop:
        # the model's images are crops at input_size: the camera it takes is the crop's
        image_size = input_size
    sizes = tuple(float(v) for v in anchors["sizes"])
    if anchors["scale_with_input"]:
        # the tuned sizes are pixels of a 990-wide image: keep them the same fraction of the image
        sizes = tuple(round(v * input_size[0] / ANCHOR_REFERENCE_WIDTH, 3) for v in sizes)
    return ModelConfig(
        backbone=train["backbone"],
        input_size=input_size,
        size_divisible=int(train["size_divisible"]),
        norm=train["norm"],
        trainable_layers=int(train["trainable_layers"]),
        fpn_channels=int(train["fpn_channels"]),
        pyramid_levels=int(train["pyramid_levels"]),
        head_depth=int(train["head_depth"]),
        crop=crop,
        crop_margin=float(train["crop_margin"]),
        smooth_l1_beta=float(train["smooth_l1_beta"]),
        anchor_sizes=sizes,
        anchor_ratios=tuple(anchors["ratios"]),
        anchor_scales=tuple(anchors["scales"]),
        vocab_size=vocab_size,
        max_tokens=int(lang["max_tokens"]),
        d_model=int(lang["d_model"]),
        heads=int(lang["heads"]),
        layers=int(lang["layers"]),
        ff_dim=int(lang["ff_dim"]),
        dropout=float(lang["dropout"]),
        visual_nodes=int(vm["visual_nodes"]),
        semantic_nodes=int(vm["semantic_nodes"]),
        hidden=tuple(vm["hidden"]),
        fusion=vm["fusion"],
        reach=vm["reach"],
        pooled_size=tuple(vm["pooled_size"]),
        camera=bool(vm["camera"]),
        teacher_forcing=float(vm["teacher_forcing"]),
        feature_dim=int(vm["feature_dim"]),
        replay=int(vm["replay"]),
        replay_batch=int(vm["replay_batch"]),
        class_prior=bool(vm["class_prior"]),
        decode=str(vm["decode"]),
        image_size=(int(image_size[0]), int(image_size[1])),
        squares=int(board["squares"]),
        square_size=float(board["square_size"]),
        block_size=float(board["block_size"]),
        levels=int(board["levels"]),
        loss_reg=float(loss["reg"]),
        loss_cls=float(loss["cls"]),
        loss_vis=float(loss["vis"]),
        loss_ground=float(loss["ground"]),
    )


__all__ = ["ModelConfig", "config_from_params", "BACKBONES", "FUSIONS", "REACHES"]
