"""Schema of params.yaml `train`: the model (model.config's keys, with the rules the config's
fields carry: each range rule is defined once, there), the optimiser and the schedule."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from core.params import Bool, Choice, Float, Int, Nullable, ParamsError, Section, Seq, Spec, Text
from model.config import (
    PRECISION_SCOPES,
    RESNET_WIDTH,
    AnchorConfig,
    BoardConfig,
    ConfigError,
    LanguageConfig,
    LossConfig,
    ModelConfig,
    VisuomotorConfig,
    config_from_params,
)

OPTIMIZERS = ("adam", "adamw")
SCHEDULES = ("plateau", "cosine")
PRECISIONS = ("auto", "fp32", "bf16")  # model.training.precision (a test pins them equal)
WORKER_STARTS = ("spawn", "forkserver", "fork")
FRAMES = ("image", "board")  # what the model sees: the whole image, or its board crop (core.crop)
MODEL = ModelConfig.rules()
ANCHORS, LANGUAGE, VISUOMOTOR, LOSS = (
    part.rules() for part in (AnchorConfig, LanguageConfig, VisuomotorConfig, LossConfig)
)


def rules_of(rules: dict[str, Spec], *names: str) -> dict[str, Spec]:
    """The config's rules of `names`, in this order (the order of the checked params)."""
    return {name: rules[name] for name in names}


class TrainSection(Section):
    """`train`'s keys, then the model config's rules across them (model.config's `check_values`, e.g.
    reach cell needs the camera): such a pair fails in the params check, before any stage works."""

    def check(self, value: Any, key: str) -> dict[str, Any]:
        checked = super().check(value, key)
        jitter = checked["crop_jitter"]
        if (jitter["scale"] or jitter["shift"]) and checked["frame"] != "board":
            raise ParamsError(f"{key}.crop_jitter", f"{jitter}: the jitter is the board crop's: frame board")
        if checked["stem"] != "resnet" and checked["pretrained"]:
            why = "torchvision's pretrained weights are the resnet stem's: a patch stem trains from random weights"
            raise ParamsError(f"{key}.stem", f"{checked['stem']!r}: {why}")
        if checked["width"] != RESNET_WIDTH and checked["pretrained"]:
            why = (
                f"torchvision's pretrained weights are {RESNET_WIDTH} channels wide: another width trains from scratch"
            )
            raise ParamsError(f"{key}.width", f"{checked['width']!r}: {why}")
        try:  # the data give the model its vocabulary, image size and board: stand-ins here, checked when they come
            config_from_params(checked, vocab_size=2, image_size=(990, 540), board=asdict(BoardConfig()))
        except ConfigError as e:
            raise ParamsError(f"{key}.{e.key}", e.reason) from None
        return checked


SECTION: dict[str, Spec] = {
    "train": TrainSection(
        {
            "backbone": MODEL["backbone"],
            "pretrained": Nullable(Text()),
            **rules_of(
                MODEL,
                "norm",
                "stem",
                "width",
                "trainable_layers",
                "fpn_channels",
                "pyramid_levels",
                "head_depth",
                "head_tower",
                "focal_loss",
            ),
            "frame": Choice(FRAMES),
            **rules_of(MODEL, "crop_margin", "crop_outline", "input_size", "size_divisible"),
            "crop_jitter": Section({"scale": Float(lo=0, hi=0.5), "shift": Float(lo=0, hi=0.25)}),
            "iterations": Int(lo=1),
            "batch_size": Int(lo=1),
            "precision": Choice(PRECISIONS),
            "precision_scope": Choice(PRECISION_SCOPES),
            "samples": Int(lo=0),
            "seed": Int(lo=0),
            "loss": Section(rules_of(LOSS, "reg", "cls", "vis", "ground")),
            "smooth_l1_beta": MODEL["smooth_l1_beta"],
            "optimizer": Section(
                {
                    "name": Choice(OPTIMIZERS),
                    "lr": Float(lo=0, lo_open=True),
                    "betas": Seq(Float(lo=0, hi=1, hi_open=True), length=2),
                    "eps": Float(lo=0, lo_open=True),
                    "weight_decay": Float(lo=0),
                }
            ),
            "warmup": Int(lo=0),
            "schedule": Choice(SCHEDULES),
            "grad_clip": Float(lo=0),
            "plateau_every": Int(lo=1),
            "plateau_patience": Int(lo=0),
            "plateau_factor": Float(lo=0, hi=1, lo_open=True, hi_open=True),
            "checkpoint_every": Int(lo=1),
            "log_every": Int(lo=1),
            "workers": Int(lo=0),
            "worker_start": Choice(WORKER_STARTS),
            "refit": Section(
                {"steps": Int(lo=0), "batch": Int(lo=1), "lr": Float(lo=0, lo_open=True), "support": Bool()}
            ),
            "anchors": Section({**rules_of(ANCHORS, "sizes", "ratios", "scales"), "scale_with_input": Bool()}),
            "language": Section(
                rules_of(LANGUAGE, "max_tokens", "d_model", "heads", "layers", "ff_dim", "dropout", "padding")
            ),
            "visuomotor": Section(
                rules_of(
                    VISUOMOTOR,
                    *("fusion", "reach", "teacher_forcing", "feature_dim", "replay", "replay_batch", "class_prior"),
                    *("decode", "on_board", "level_features", "block_levels", "sentence_levels", "camera"),
                    "sentence_levels_alone",
                    *("visual_nodes", "semantic_nodes", "hidden", "pooled_size"),
                )
            ),
        }
    )
}
