"""The model's configuration: `ModelConfig`, composed like params.yaml's `train` section (anchors,
language, visuomotor, loss) plus the board geometry and the detection post-processing. It is
built from params generically (`from_mapping`) and stored as one flat dict (`to_dict`)."""

from __future__ import annotations

import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, ClassVar, TypeVar, cast

from core.blocks import CLASS_NAMES
from core.crop import BoardRegion
from core.params import Bool, Choice, Float, Int, ParamsError, Seq, Spec

RESNETS = tuple(f"resnet{depth}" for depth in (10, 18, 34, 50, 101, 152))  # resnet10: 1 block per stage
BACKBONES = (
    *RESNETS,
    *("mobilenet_v2", "mobilenet_v3_large", "mobilenet_v3_small", "densenet121"),
)
FUSIONS = ("paper", "pooled", "grounded")
REACHES = ("regress", "cell")
DECODES = ("mean", "mode")  # the grounded head at inference (model.grounding)
NORMS = ("auto", "batch", "frozen", "group")
STEMS = ("resnet", "patch")  # resnet: 7 x 7 stride-2 conv + 3 x 3 max-pool; patch: one 4 x 4 stride-4 conv
HEAD_TOWERS = ("separate", "shared")  # the detection sub-heads' conv towers: torchvision's two, or one for both
FOCAL_LOSSES = ("torchvision", "batched")  # the focal loss: torchvision's per image, or the batch's at once
PRECISION_SCOPES = ("detector", "grounding")  # what training autocasts: the detector, or its grounding tower too
PADDINGS = ("fixed", "longest")  # the language encoder's width: max_tokens, or each batch's longest sentence
RESNET_WIDTH = 64  # torchvision's ResNets: channels of the stem and layer1, doubled at each later stage
ANCHOR_REFERENCE_WIDTH = 990  # image width the paper's anchor sizes were tuned for
PartT = TypeVar("PartT", bound="Part")


class ConfigError(ValueError):
    """A value, or values together, that cannot build a model: `key` as params.yaml's `train`
    section spells it (e.g. visuomotor.reach), `reason` what is wrong."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"model config: {key}: {reason}")
        self.key = key
        self.reason = reason


def rule(default: Any, spec: Spec) -> Any:
    """A field with its default and its value's rule: the core.params Spec of its params key."""
    return field(default=default, metadata={"rule": spec})


def constant(default: Any) -> Any:
    """A field that no params key sets: the builder (`from_mapping`) keeps its default."""
    return field(default=default, metadata={"constant": True})


class Part:
    """Base of the config's frozen dataclasses: lists become tuples (configs compare alike), each
    field's `rule` (the Spec pipeline/params/train.py gives its key; a test pins them equal) and the
    rules across values (`check_values`) are checked: a config built without params is checked too."""

    SECTION: ClassVar[str] = ""  # the part's key in params `train` ("" at the top)
    FLAT_PREFIX: ClassVar[str] = ""  # its fields' prefix in the flat dict (to_dict)

    def __post_init__(self) -> None:
        for f in fields(cast(Any, self)):
            value = getattr(self, f.name)
            if isinstance(value, list):
                object.__setattr__(self, f.name, tuple(value))
        self.validate()

    @classmethod
    def rules(cls) -> dict[str, Spec]:
        """Each field's rule, by field name."""
        return {f.name: f.metadata["rule"] for f in fields(cast(Any, cls)) if "rule" in f.metadata}

    def key(self, name: str) -> str:
        return f"{self.SECTION}.{name}" if self.SECTION else name  # as params.yaml's `train` spells it

    def fail(self, name: str, why: str) -> ConfigError:
        return ConfigError(self.key(name), f"{getattr(self, name)!r}: {why}")

    def validate(self) -> None:
        """Raise ConfigError (a ValueError) naming the key when a value cannot build a model."""
        for name, spec in self.rules().items():
            value = getattr(self, name)
            try:
                spec.check(list(value) if isinstance(value, tuple) else value, self.key(name))
            except ParamsError as e:
                raise ConfigError(e.key, e.reason) from None
        self.check_values()

    def check_values(self) -> None:
        """The rules across values (none here)."""


@dataclass(frozen=True)
class AnchorConfig(Part):
    """params `train.anchors`: one size per pyramid level from P3 (pixels of the model's input),
    the ratios and scales. Defaults: the original implementation's tuned values (paper.md)."""

    SECTION = "anchors"
    FLAT_PREFIX = "anchor_"
    sizes: tuple[float, ...] = rule((30, 53, 90, 100, 150), Seq(Float(lo=0, lo_open=True), min_len=3))
    ratios: tuple[float, ...] = rule((0.5, 1.0, 1.5), Seq(Float(lo=0, lo_open=True), min_len=1))
    scales: tuple[float, ...] = rule((1.0, 1.26, 1.587), Seq(Float(lo=0, lo_open=True), min_len=1))


@dataclass(frozen=True)
class LanguageConfig(Part):
    """params `train.language`: the Transformer encoder over token ids (id 0 is padding)."""

    SECTION = "language"
    max_tokens: int = rule(64, Int(lo=1))
    d_model: int = rule(128, Int(lo=1))
    heads: int = rule(4, Int(lo=1))
    layers: int = rule(2, Int(lo=1))
    ff_dim: int = rule(256, Int(lo=1))
    dropout: float = rule(0.1, Float(lo=0, hi=1, hi_open=True))
    padding: str = rule("fixed", Choice(PADDINGS))  # fixed: every sentence to max_tokens; longest: the batch's longest

    def check_values(self) -> None:
        if self.d_model % self.heads:
            raise self.fail("d_model", f"must be divisible by heads={self.heads}")


@dataclass(frozen=True)
class VisuomotorConfig(Part):
    """params `train.visuomotor`: the joints head (field order: the flat dict's)."""

    SECTION = "visuomotor"
    visual_nodes: int = rule(4, Int(lo=1))  # values per anchor of the visual-node subnet (like box regression)
    semantic_nodes: int = rule(4, Int(lo=1))  # dense units per token of the encoded sentence
    hidden: tuple[int, ...] = rule((900, 900), Seq(Int(lo=1), min_len=1))
    joints: int = constant(6)  # NICO's arm joints: the head's outputs
    reach: str = rule("regress", Choice(REACHES))  # grounded: an MLP regresses the joints, or score the cells
    fusion: str = rule("paper", Choice(FUSIONS))  # paper: every anchor; pooled: pyramid pooled; model.grounding
    pooled_size: tuple[int, int] = rule((9, 16), Seq(Int(lo=1), length=2))  # (height, width) per level: pooled
    teacher_forcing: float = rule(0.5, Float(lo=0, hi=1))  # grounded: share of samples fed the true target box
    feature_dim: int = rule(0, Int(lo=0))  # grounded: attended visual features beside the box geometry
    replay: int = rule(0, Int(lo=0))  # grounded: the MLP also fits the last N samples' true boxes (0 = off)
    replay_batch: int = rule(64, Int(lo=1))  # rows drawn from that memory per step
    camera: bool = rule(False, Bool())  # the image's camera (intrinsics, board pose) as an input of the joints
    class_prior: bool = rule(False, Bool())  # grounded, loss cls > 0: the attention reads the named class's scores
    decode: str = rule("mean", Choice(DECODES))  # grounded, at inference: mean (expected) or mode (top ones)
    on_board: bool = rule(False, Bool())  # grounded, at inference: attend only where a block can stand, on the board
    level_features: bool = rule(False, Bool())  # reach cell: per-level logits from the attended image features
    block_levels: bool = rule(False, Bool())  # level_features: the level head also learns every matched block's level
    sentence_levels: bool = rule(False, Bool())  # reach cell: per-level logits from the sentence too
    sentence_levels_alone: bool = rule(False, Bool())  # sentence_levels: they also learn the target's level alone

    def check_values(self) -> None:
        if self.reach == "cell" and self.fusion != "grounded":
            raise self.fail(
                "reach", "the cell head scores cells through the grounded head's camera rays: fusion grounded"
            )
        if self.reach == "cell" and not self.camera:
            raise self.fail("reach", "the cell head needs the camera (visuomotor.camera: true)")
        if self.level_features and self.reach != "cell":
            raise self.fail("level_features", "per-level logits are added to the cell head's: reach cell")
        if self.block_levels and not self.level_features:
            raise self.fail("block_levels", "trains the level head of level_features: level_features true")
        if self.sentence_levels and self.reach != "cell":
            raise self.fail("sentence_levels", "per-level logits are added to the cell head's: reach cell")
        if self.sentence_levels_alone and not self.sentence_levels:
            raise self.fail("sentence_levels_alone", "trains the sentence's per-level logits: sentence_levels true")
        if self.replay and self.feature_dim:
            raise self.fail("replay", "replay fits the MLP on stored boxes: it needs feature_dim 0")
        if self.on_board and self.fusion == "grounded" and not self.camera:
            raise self.fail("on_board", "casts the anchors' rays onto the board through the camera: camera true")


@dataclass(frozen=True)
class BoardConfig(Part):
    """params `backgrounds.board` (the part the model uses): the crop, the cell head's grid and
    the grounded head's camera rays (metres)."""

    SECTION = "board"
    squares: int = 8
    square_size: float = 0.03
    block_size: float = 0.026
    levels: int = 8


@dataclass(frozen=True)
class LossConfig(Part):
    """params `train.loss`: reg * SL1(boxes) + cls * FL(classes) + vis * MSE(joints) (+ ground: the
    grounded head's attention loss, unused by other fusions); 0 turns a task off."""

    SECTION = "loss"
    FLAT_PREFIX = "loss_"
    reg: float = rule(1.0, Float(lo=0))
    cls: float = rule(1.0, Float(lo=0))
    vis: float = rule(1.0, Float(lo=0))
    ground: float = rule(0.0, Float(lo=0))


@dataclass(frozen=True)
class DetectionConfig(Part):
    """Detection post-processing (torchvision's RetinaNet defaults; no params keys)."""

    SECTION = "detection"
    score_thresh: float = 0.05
    nms_thresh: float = 0.5
    detections_per_img: int = 300
    topk_candidates: int = 1000


@dataclass(frozen=True)
class ModelConfig(Part):
    """Everything needed to build the network (and nothing about how it is trained); the parts
    mirror params.yaml's `train` subsections, the top-level fields its top-level keys.

    The defaults describe the paper's network for library use (`ModelConfig(vocab_size=...)`);
    the pipeline never falls back on them: `config_from_params` takes every value from params.yaml
    (the `constant` fields excepted: no params key sets them)."""

    backbone: str = rule("resnet152", Choice(BACKBONES))
    input_size: tuple[int, int] = rule((990, 540), Seq(Int(lo=32), length=2))  # (width, height) the model sees
    size_divisible: int = rule(32, Int(lo=32))  # the batched image is padded to a multiple (torchvision's default)
    norm: str = rule("auto", Choice(NORMS))  # auto: BN, frozen with pretrained weights; group: GroupNorm
    stem: str = rule("resnet", Choice(STEMS))  # a ResNet's layers before layer1 (C1 at stride 4 either way)
    width: int = rule(RESNET_WIDTH, Int(lo=8))  # a ResNet's channels of the stem and layer1, doubled per stage
    trainable_layers: int = rule(5, Int(lo=0, hi=5))  # ResNet stages left trainable (5 = all, as the paper)
    fpn_channels: int = rule(256, Int(lo=8))
    pyramid_levels: int = rule(5, Int(lo=3, hi=5))  # 5: P3-P7 (RetinaNet, the paper); 3: P3-P5 only
    head_depth: int = rule(4, Int(lo=1, hi=4))  # conv layers of the classification and regression heads
    head_tower: str = rule("separate", Choice(HEAD_TOWERS))  # separate: torchvision's two towers; shared: one
    focal_loss: str = rule("torchvision", Choice(FOCAL_LOSSES))  # batched: one for the batch, softplus by log
    crop: bool = False  # the model sees the board crop of each image (core.crop): params frame: board
    crop_margin: float = rule(0.02, Float(lo=0))  # metres around the board's squared area inside the crop
    crop_outline: bool = rule(False, Bool())  # crop: grey outside the region's projected outline
    class_names: tuple[str, ...] = constant(CLASS_NAMES)
    anchors: AnchorConfig = AnchorConfig()
    smooth_l1_beta: float = rule(1.0 / 9.0, Float(lo=0, lo_open=True))  # keras-retinanet's sigma 3 (torchvision: 1)
    vocab_size: int = 2  # the vocabulary's words (from the data)
    language: LanguageConfig = LanguageConfig()
    visuomotor: VisuomotorConfig = VisuomotorConfig()
    image_size: tuple[int, int] = (990, 540)  # (width, height) of the stored images, where K holds
    board: BoardConfig = BoardConfig()
    loss: LossConfig = LossConfig()
    detection: DetectionConfig = constant(DetectionConfig())

    def check_values(self) -> None:
        if self.size_divisible % 32:
            raise self.fail("size_divisible", "must be a positive multiple of 32 (the C5 stride)")
        if self.pyramid_levels not in (3, 5):
            raise self.fail("pyramid_levels", "expected 3 (P3-P5) or 5 (P3-P7)")
        if len(self.anchors.sizes) != self.pyramid_levels:
            why = f"expected {self.pyramid_levels} sizes, one per pyramid level from P3"
            raise ConfigError("anchors.sizes", f"{self.anchors.sizes!r}: {why}")
        if len(self.class_names) < 1 or len(set(self.class_names)) != len(self.class_names):
            raise self.fail("class_names", "expected distinct names")
        if self.vocab_size < 2:
            raise self.fail("vocab_size", "vocabulary needs <pad> and <unk>")
        if self.stem != "resnet" and self.backbone not in RESNETS:
            raise self.fail("stem", f"the stem is a ResNet's: backbone {self.backbone!r} keeps its own")
        if self.width != RESNET_WIDTH and self.backbone not in RESNETS:
            raise self.fail("width", f"the width is a ResNet's: backbone {self.backbone!r} keeps its own")
        if self.crop_outline and not self.crop:
            raise self.fail("crop_outline", "the outline is the board crop's: frame board")
        if self.language.padding == "longest" and self.visuomotor.fusion != "grounded":
            why = f"fusion {self.visuomotor.fusion!r} reads every token position (a dense layer max_tokens wide)"
            raise ConfigError("language.padding", f"'longest' is the grounded fusion's: {why}")

    def board_region(self) -> BoardRegion | None:
        """The region the board crop frames (core.crop), or None when the model sees whole images."""
        if not self.crop:
            return None
        b = self.board
        return BoardRegion(b.squares * b.square_size, b.levels * b.block_size, self.crop_margin, self.crop_outline)

    @property
    def uses_class_prior(self) -> bool:
        """class_prior where it applies: the grounded head, and a trained classification head to
        read (a loss ablation with cls 0 trains without it)."""
        return self.visuomotor.class_prior and self.visuomotor.fusion == "grounded" and self.loss.cls > 0

    @property
    def num_cells(self) -> int:
        """Grid cells of the board (squares x squares x levels): the cell head's classes."""
        return self.board.squares * self.board.squares * self.board.levels

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def anchors_per_location(self) -> int:
        return len(self.anchors.ratios) * len(self.anchors.scales)

    @property
    def padded_size(self) -> tuple[int, int]:
        """(height, width) of the batched image the backbone sees."""
        width, height = self.input_size
        step = self.size_divisible
        return (math.ceil(height / step) * step, math.ceil(width / step) * step)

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
        """The flat dict that checkpoints, config.json and the resume fingerprint store (FLAT_KEYS;
        a key of ADDED_KEYS only where it differs from its default)."""
        flat: dict[str, Any] = {}
        for key, part, name in FLAT_KEYS:
            value = getattr(getattr(self, part) if part else self, name)
            if key in ADDED_KEYS and value == ADDED_KEYS[key]:
                continue
            flat[key] = list(value) if isinstance(value, tuple) else value
        return flat

    @classmethod
    def from_dict(cls, flat: Mapping[str, Any]) -> ModelConfig:
        """Inverse of to_dict (a key left out keeps its default); unknown keys are an error (a
        typo must not pass silently)."""
        unknown = sorted(set(flat) - {key for key, _, _ in FLAT_KEYS})
        if unknown:
            raise ValueError(f"model config: unknown keys {unknown}")
        top: dict[str, Any] = {}
        parts: dict[str, dict[str, Any]] = {}
        for key, part, name in FLAT_KEYS:
            if key in flat:
                (parts.setdefault(part, {}) if part else top)[name] = flat[key]
        hints = typing.get_type_hints(cls)
        return cls(**top, **{name: hints[name](**values) for name, values in parts.items()})


def _is_part(kind: Any) -> bool:
    return isinstance(kind, type) and is_dataclass(kind) and issubclass(kind, Part)


def _flat_keys() -> tuple[tuple[str, str | None, str], ...]:
    """(flat key, part or None, field) in the flat dict's order: a part's fields stand in line where
    the part stands, prefixed by its FLAT_PREFIX (anchors.sizes -> anchor_sizes, loss.reg -> loss_reg)."""
    hints = typing.get_type_hints(ModelConfig)
    keys: list[tuple[str, str | None, str]] = []
    for f in fields(ModelConfig):
        kind = hints[f.name]
        if _is_part(kind):
            keys += [(kind.FLAT_PREFIX + sub.name, f.name, sub.name) for sub in fields(kind)]
        else:
            keys.append((f.name, None, f.name))
    return tuple(keys)


FLAT_KEYS = _flat_keys()


def _added_keys(*keys: str) -> dict[str, Any]:
    """{flat key: its field's default} for keys added after the first checkpoints were written."""
    hints = typing.get_type_hints(ModelConfig)
    out: dict[str, Any] = {}
    for key, part, name in FLAT_KEYS:
        if key in keys:
            owner = hints[part] if part else ModelConfig
            out[key] = next(f.default for f in fields(owner) if f.name == name)
    return out


# Written to the flat dict only where set (not their default), so that a config which does not use
# them keeps the checkpoint bytes and the resume fingerprint it had before they existed.
ADDED_KEYS = _added_keys(
    "crop_outline",
    "stem",
    "width",
    "on_board",
    "level_features",
    "block_levels",
    "sentence_levels",
    "sentence_levels_alone",
    "head_tower",
    "padding",
    "focal_loss",
)


def _convert(kind: Any, value: Any, key: str) -> Any:
    """`value` as a field of type `kind` holds it: a mapping as the part it describes, a list as
    a tuple (item by item), an int as a float where the field is a float."""
    if _is_part(kind):
        return value if isinstance(value, kind) else from_mapping(kind, value, f"{key}.")
    if typing.get_origin(kind) is tuple and isinstance(value, (list, tuple)):
        args = typing.get_args(kind)
        items = [args[0]] * len(value) if args[-1:] == (Ellipsis,) else list(args)
        if len(items) != len(value):
            return tuple(value)  # the length rule reports it
        return tuple(_convert(item, v, key) for item, v in zip(items, value))
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def from_mapping(cls: type[PartT], data: Mapping[str, Any], where: str = "") -> PartT:
    """The config dataclass `cls` from `data`, field by field (`_convert`; a part from its
    sub-mapping). Keys that are no field (training-only keys) are ignored; a field missing from
    `data` is a KeyError naming its dotted key (`constant` fields keep their default)."""
    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    for f in fields(cast(Any, cls)):
        if f.metadata.get("constant"):
            continue
        if f.name not in data:
            raise KeyError(f"{where}{f.name}")
        values[f.name] = _convert(hints[f.name], data[f.name], f"{where}{f.name}")
    return cls(**values)


def config_from_params(
    train: dict[str, Any], vocab_size: int, image_size: tuple[int, int], board: dict[str, Any]
) -> ModelConfig:
    """The model config from params.yaml's `train` section (keys documented there; every one is
    required: params.yaml, not this class's defaults, is the pipeline's one source), the stored
    image size and the board geometry (`backgrounds.board`)."""
    input_size = cast("tuple[int, int]", tuple(int(v) for v in train["input_size"]))
    crop = train["frame"] == "board"
    if crop:
        # the model's images are crops at input_size: the camera it takes is the crop's
        image_size = input_size
    sizes = tuple(float(v) for v in train["anchors"]["sizes"])
    if train["anchors"]["scale_with_input"]:
        # the tuned sizes are pixels of a 990-wide image: keep them the same fraction of the image
        sizes = tuple(round(v * input_size[0] / ANCHOR_REFERENCE_WIDTH, 3) for v in sizes)
    source = {
        **train,
        "input_size": input_size,
        "crop": crop,
        "anchors": {**train["anchors"], "sizes": sizes},
        "vocab_size": vocab_size,
        "image_size": (int(image_size[0]), int(image_size[1])),
        "board": board,
    }
    return from_mapping(ModelConfig, source)


__all__ = [
    "ModelConfig",
    "ConfigError",
    "config_from_params",
    "from_mapping",
    "FLAT_KEYS",
    "ADDED_KEYS",
    "BACKBONES",
    "FUSIONS",
    "REACHES",
]
