"""Schema of params.yaml `train`: the model (model.config's keys), the optimiser and the schedule."""

from __future__ import annotations

from core.params import Bool, Choice, Float, Int, Nullable, Section, Seq, Spec, Text
from model.config import BACKBONES, DECODES, FUSIONS, NORMS, REACHES

OPTIMIZERS = ("adam", "adamw")
SCHEDULES = ("plateau", "cosine")
WORKER_STARTS = ("spawn", "forkserver", "fork")
FRAMES = ("image", "board")  # what the model sees: the whole image, or its board crop (core.crop)

SECTION: dict[str, Spec] = {
    "train": Section(
        {
            "backbone": Choice(BACKBONES),
            "pretrained": Nullable(Text()),
            "norm": Choice(NORMS),
            "trainable_layers": Int(lo=0, hi=5),
            "fpn_channels": Int(lo=8),
            "pyramid_levels": Int(lo=3, hi=5),
            "head_depth": Int(lo=1, hi=4),
            "frame": Choice(FRAMES),
            "crop_margin": Float(lo=0),
            "input_size": Seq(Int(lo=32), length=2),
            "size_divisible": Int(lo=32),
            "iterations": Int(lo=1),
            "batch_size": Int(lo=1),
            "samples": Int(lo=0),
            "seed": Int(lo=0),
            "loss": Section({k: Float(lo=0) for k in ("reg", "cls", "vis", "ground")}),
            "smooth_l1_beta": Float(lo=0, lo_open=True),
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
            "anchors": Section(
                {
                    "sizes": Seq(Float(lo=0, lo_open=True), min_len=3),
                    "ratios": Seq(Float(lo=0, lo_open=True), min_len=1),
                    "scales": Seq(Float(lo=0, lo_open=True), min_len=1),
                    "scale_with_input": Bool(),
                }
            ),
            "language": Section(
                {
                    "max_tokens": Int(lo=1),
                    "d_model": Int(lo=1),
                    "heads": Int(lo=1),
                    "layers": Int(lo=1),
                    "ff_dim": Int(lo=1),
                    "dropout": Float(lo=0, hi=1, hi_open=True),
                }
            ),
            "visuomotor": Section(
                {
                    "fusion": Choice(FUSIONS),
                    "reach": Choice(REACHES),
                    "teacher_forcing": Float(lo=0, hi=1),
                    "feature_dim": Int(lo=0),
                    "replay": Int(lo=0),
                    "replay_batch": Int(lo=1),
                    "class_prior": Bool(),
                    "decode": Choice(DECODES),
                    "camera": Bool(),
                    "visual_nodes": Int(lo=1),
                    "semantic_nodes": Int(lo=1),
                    "hidden": Seq(Int(lo=1), min_len=1),
                    "pooled_size": Seq(Int(lo=1), length=2),
                }
            ),
        }
    )
}
