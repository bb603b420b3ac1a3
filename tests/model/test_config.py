"""ModelConfig: nested like params.yaml's `train`, stored as the flat dict that checkpoints, config.json
and the resume fingerprint have always held (same keys, order, values and types), every value's rule
the params schema's."""

from __future__ import annotations

import copy
import hashlib
import json
import typing
from dataclasses import fields, replace

import pytest

from core.blocks import CLASS_NAMES
from core.params import Section
from model.config import (
    ADDED_KEYS,
    FLAT_KEYS,
    AnchorConfig,
    LanguageConfig,
    LossConfig,
    ModelConfig,
    VisuomotorConfig,
    config_from_params,
    from_mapping,
)
from pipeline.params import train as train_schema
from tests.fixtures.project import PARAMS

# The flat dict's keys in their order, as written by every checkpoint so far (model.pt, config.json);
# keys added since (ADDED_KEYS: level_features) are written only where set.
TODAYS_KEYS = [
    "backbone", "input_size", "size_divisible", "norm", "trainable_layers", "fpn_channels", "pyramid_levels",
    "head_depth", "crop", "crop_margin", "class_names", "anchor_sizes", "anchor_ratios", "anchor_scales",
    "smooth_l1_beta", "vocab_size", "max_tokens", "d_model", "heads", "layers", "ff_dim", "dropout",
    "visual_nodes", "semantic_nodes", "hidden", "joints", "reach", "fusion", "pooled_size", "teacher_forcing",
    "feature_dim", "replay", "replay_batch", "camera", "class_prior", "decode", "image_size", "squares",
    "square_size", "block_size", "levels", "loss_reg", "loss_cls", "loss_vis", "loss_ground", "score_thresh",
    "nms_thresh", "detections_per_img", "topk_candidates",
]  # fmt: skip

# The library defaults' flat dict, as the flat dataclass wrote it before the config was nested.
TODAYS_DEFAULTS = {
    "backbone": "resnet152", "input_size": [990, 540], "size_divisible": 32, "norm": "auto", "trainable_layers": 5,
    "fpn_channels": 256, "pyramid_levels": 5, "head_depth": 4, "crop": False, "crop_margin": 0.02,
    "class_names": list(CLASS_NAMES), "anchor_sizes": [30, 53, 90, 100, 150], "anchor_ratios": [0.5, 1.0, 1.5],
    "anchor_scales": [1.0, 1.26, 1.587], "smooth_l1_beta": 1.0 / 9.0, "vocab_size": 2, "max_tokens": 64,
    "d_model": 128, "heads": 4, "layers": 2, "ff_dim": 256, "dropout": 0.1, "visual_nodes": 4, "semantic_nodes": 4,
    "hidden": [900, 900], "joints": 6, "reach": "regress", "fusion": "paper", "pooled_size": [9, 16],
    "teacher_forcing": 0.5, "feature_dim": 0, "replay": 0, "replay_batch": 64, "camera": False,
    "class_prior": False, "decode": "mean", "image_size": [990, 540], "squares": 8, "square_size": 0.03,
    "block_size": 0.026, "levels": 8, "loss_reg": 1.0, "loss_cls": 1.0, "loss_vis": 1.0, "loss_ground": 0.0,
    "score_thresh": 0.05, "nms_thresh": 0.5, "detections_per_img": 300, "topk_candidates": 1000,
}  # fmt: skip
# sha256 of json.dumps(defaults' dict, sort_keys=True, default=list): model.training.loop.fingerprint's text
TODAYS_DEFAULTS_SHA = "8c215eb335bd0d7abf208a9a173c531ab81f1caa537b24ba229bb2c89ad75af3"

# Where the old field-by-field copy took each flat key from (params `train`, or backgrounds.board).
FROM_TRAIN = {
    "backbone": "backbone", "size_divisible": "size_divisible", "norm": "norm",
    "trainable_layers": "trainable_layers", "fpn_channels": "fpn_channels", "pyramid_levels": "pyramid_levels",
    "head_depth": "head_depth", "crop_margin": "crop_margin", "smooth_l1_beta": "smooth_l1_beta",
    "anchor_ratios": "anchors.ratios", "anchor_scales": "anchors.scales",
    **{k: f"language.{k}" for k in ("max_tokens", "d_model", "heads", "layers", "ff_dim", "dropout")},
    **{
        k: f"visuomotor.{k}"
        for k in (
            "visual_nodes", "semantic_nodes", "hidden", "fusion", "reach", "pooled_size", "camera",
            "teacher_forcing", "feature_dim", "replay", "replay_batch", "class_prior", "decode",
        )
    },
    **{f"loss_{k}": f"loss.{k}" for k in ("reg", "cls", "vis", "ground")},
}  # fmt: skip


def dotted(mapping: dict, key: str):
    for part in key.split("."):
        mapping = mapping[part]
    return mapping


def from_params(train: dict | None = None, vocab_size: int = 37) -> ModelConfig:
    train = PARAMS["train"] if train is None else train
    return config_from_params(train, vocab_size=vocab_size, image_size=(990, 540), board=PARAMS["backgrounds"]["board"])


def test_the_flat_dict_of_params_yaml_is_todays() -> None:
    train, board = PARAMS["train"], PARAMS["backgrounds"]["board"]
    cfg = from_params()
    flat = cfg.to_dict()
    assert [key for key in flat if key not in ADDED_KEYS] == TODAYS_KEYS
    assert TODAYS_KEYS == [key for key, _, _ in FLAT_KEYS if key not in ADDED_KEYS]
    # an added key is written where it differs from its default: params.yaml sets width, focal_loss, padding, ...
    added = ["width", "focal_loss", "padding", "on_board", "level_features", "block_levels", "sentence_levels"]
    assert [key for key in flat if key in ADDED_KEYS] == added
    assert flat["level_features"] is train["visuomotor"]["level_features"] is True
    for key, where in FROM_TRAIN.items():
        value = dotted(train, where)
        assert flat[key] == value and type(flat[key]) is type(value), key
    for key in ("squares", "square_size", "block_size", "levels"):
        assert flat[key] == board[key] and type(flat[key]) is type(board[key]), key
    crop = train["frame"] == "board"
    assert flat["crop"] is crop and flat["input_size"] == train["input_size"]
    assert flat["image_size"] == (train["input_size"] if crop else [990, 540])
    if not train["anchors"]["scale_with_input"]:
        assert flat["anchor_sizes"] == [float(s) for s in train["anchors"]["sizes"]]
    assert flat["vocab_size"] == 37 and flat["class_names"] == list(CLASS_NAMES) and flat["joints"] == 6
    assert {k: flat[k] for k in TODAYS_KEYS[-4:]} == {k: TODAYS_DEFAULTS[k] for k in TODAYS_KEYS[-4:]}
    # the checkpoint reads it back: the same config, the same dict in the same order
    again = ModelConfig.from_dict(json.loads(json.dumps(flat)))
    assert again == cfg and json.dumps(again.to_dict()) == json.dumps(flat)


def test_the_defaults_flat_dict_and_its_fingerprint_text_are_todays() -> None:
    flat = ModelConfig().to_dict()
    assert json.dumps(flat) == json.dumps(TODAYS_DEFAULTS)
    assert [type(v) for v in flat.values()] == [type(v) for v in TODAYS_DEFAULTS.values()]
    text = json.dumps(flat, sort_keys=True, default=list)
    assert hashlib.sha256(text.encode()).hexdigest() == TODAYS_DEFAULTS_SHA
    assert ModelConfig.from_dict(TODAYS_DEFAULTS) == ModelConfig()  # a checkpoint written before loads


def test_an_added_key_is_written_where_set_and_read_back() -> None:
    vm = VisuomotorConfig(
        fusion="grounded",
        camera=True,
        reach="cell",
        level_features=True,
        block_levels=True,
        sentence_levels=True,
        sentence_levels_alone=True,
        on_board=True,
    )
    cfg = ModelConfig(
        visuomotor=vm,
        crop=True,
        crop_outline=True,
        backbone="resnet10",
        stem="patch",
        width=32,
        head_tower="shared",
        focal_loss="batched",
        language=LanguageConfig(padding="longest"),
    )
    flat = cfg.to_dict()
    assert flat["level_features"] is True and flat["block_levels"] is True and flat["sentence_levels"] is True
    assert flat["sentence_levels_alone"] is True and flat["crop_outline"] is True and flat["on_board"] is True
    assert list(flat) == [key for key, _, _ in FLAT_KEYS]  # in their places, after decode
    assert ModelConfig.from_dict(json.loads(json.dumps(flat))) == cfg
    assert "level_features" not in replace(cfg, visuomotor=VisuomotorConfig(), language=LanguageConfig()).to_dict()
    assert "crop_outline" not in replace(cfg, crop_outline=False).to_dict()
    assert flat["stem"] == "patch" and "stem" not in replace(cfg, stem="resnet").to_dict()
    assert flat["width"] == 32 and "width" not in replace(cfg, width=64).to_dict()
    assert flat["head_tower"] == "shared" and "head_tower" not in replace(cfg, head_tower="separate").to_dict()
    assert flat["padding"] == "longest" and "padding" not in replace(cfg, language=LanguageConfig()).to_dict()
    assert flat["focal_loss"] == "batched" and "focal_loss" not in replace(cfg, focal_loss="torchvision").to_dict()
    with pytest.raises(ValueError, match="crop_outline"):
        replace(cfg, crop=False)
    assert "block_levels" not in replace(cfg, visuomotor=replace(vm, block_levels=False)).to_dict()
    alone_off = replace(vm, sentence_levels_alone=False)
    assert "sentence_levels_alone" not in replace(cfg, visuomotor=alone_off).to_dict()
    assert "sentence_levels" not in replace(cfg, visuomotor=replace(alone_off, sentence_levels=False)).to_dict()


def test_the_parts_mirror_params_train() -> None:
    cfg = from_params()
    train = PARAMS["train"]
    assert cfg.language == LanguageConfig(**train["language"])
    assert cfg.loss == LossConfig(**train["loss"])
    assert cfg.visuomotor == VisuomotorConfig(**train["visuomotor"])
    assert cfg.anchors.ratios == tuple(train["anchors"]["ratios"]) and isinstance(cfg.anchors.sizes, tuple)


def test_from_mapping_ignores_training_keys_and_names_a_missing_key() -> None:
    assert from_mapping(LossConfig, {"reg": 1, "cls": 0.5, "vis": 1.0, "ground": 0.0, "lr": 3}) == LossConfig(
        1.0, 0.5, 1.0, 0.0
    )
    assert type(from_mapping(LossConfig, {"reg": 1, "cls": 1, "vis": 1, "ground": 0}).reg) is float
    assert from_mapping(AnchorConfig, {"sizes": [1, 2, 3], "ratios": [1], "scales": [1.0], "x": 0}).sizes == (
        1.0,
        2.0,
        3.0,
    )
    train = copy.deepcopy(PARAMS["train"])
    del train["visuomotor"]["decode"]
    with pytest.raises(KeyError, match="visuomotor.decode"):
        from_params(train)
    train = copy.deepcopy(PARAMS["train"])
    del train["fpn_channels"]
    with pytest.raises(KeyError, match="fpn_channels"):
        from_params(train)
    # training-only keys are not the model's: changing them changes nothing
    train = {**copy.deepcopy(PARAMS["train"]), "iterations": 1, "workers": 7, "optimizer": {}}
    assert from_params(train) == from_params()


def test_every_value_rule_is_the_params_schemas() -> None:
    """The rules a ModelConfig checks are the Specs of pipeline/params/train.py, key for key."""
    schema = train_schema.SECTION["train"]
    assert isinstance(schema, Section)
    hints = typing.get_type_hints(ModelConfig)
    checked = 0
    for name, spec in ModelConfig.rules().items():
        assert schema.keys[name] == spec, name
        checked += 1
    for f in fields(ModelConfig):
        part = hints[f.name]
        if f.name in schema.keys and isinstance(schema.keys[f.name], Section):
            section = schema.keys[f.name]
            assert isinstance(section, Section) and part.SECTION == f.name
            for name, spec in part.rules().items():
                assert section.keys[name] == spec, f"{f.name}.{name}"
                checked += 1
            # every model key of the section has its rule here
            assert set(part.rules()) == {x.name for x in fields(part) if not x.metadata.get("constant")}
    assert checked == 15 + 3 + 7 + 18 + 4


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: ModelConfig(backbone="vgg16"), "model config: backbone: 'vgg16' .*expected one of"),
        (lambda: ModelConfig(size_divisible=48), "size_divisible: 48: must be a positive multiple of 32"),
        (lambda: ModelConfig(fpn_channels=4), "fpn_channels: 4 .*>= 8"),
        (lambda: VisuomotorConfig(fusion="late"), "visuomotor.fusion: 'late'"),
        (lambda: VisuomotorConfig(reach="cell", fusion="grounded"), "visuomotor.reach: .*needs the camera"),
        (lambda: VisuomotorConfig(level_features=True), "visuomotor.level_features: True: .*reach cell"),
        (lambda: VisuomotorConfig(pooled_size=(3,)), r"visuomotor.pooled_size: \[3\]"),
        (lambda: LanguageConfig(d_model=10, heads=4), "language.d_model: 10: must be divisible by heads=4"),
        (lambda: LossConfig(reg=float("nan")), "loss.reg: nan"),
        (lambda: ModelConfig(anchors=AnchorConfig(sizes=(1, 2, 3))), "anchors.sizes: .*expected 5 sizes"),
        (lambda: ModelConfig(vocab_size=1), "vocab_size: 1: "),
        (lambda: ModelConfig.from_dict({"anchor_ratios": []}), r"anchors.ratios: \[\]"),
    ],
)
def test_a_library_user_gets_a_value_error_naming_the_key(build, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        build()
