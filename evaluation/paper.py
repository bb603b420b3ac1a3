"""The paper's figures (Kerzel, Abawi, Eppe, Wermter, IEEE TCDS 2020) that the report and the study
tables set beside ours."""

from __future__ import annotations

# Table III: validation instances and mAP per class, ResNet-152 RetinaNet (best trial).
PAPER_CLASS_AP: dict[str, tuple[int, float]] = {
    "cube_magenta": (297, 0.8664),
    "cube_green": (5355, 0.9143),
    "cube_white": (2001, 0.8884),
    "cube_red": (6132, 0.9091),
    "cube_yellow": (4128, 0.9277),
    "cube_gray": (5718, 0.8928),
    "cube_cyan": (1125, 0.9514),
    "cube_blue": (3783, 0.9367),
    "pyramid_magenta": (255, 0.9545),
    "pyramid_green": (342, 0.9547),
    "pyramid_white": (69, 0.5431),
    "pyramid_red": (534, 0.9627),
    "pyramid_yellow": (342, 0.9611),
    "pyramid_gray": (423, 0.8782),
    "pyramid_cyan": (381, 0.9585),
    "pyramid_blue": (276, 0.7556),
}


PAPER_MAP = 0.9130


# Table II: mAP by backbone (three trials).
PAPER_BACKBONE_MAP = {
    "Mobilenet128": 0.124,
    "Mobilenet160": 0.583,
    "Mobilenet224": 0.668,
    "Densenet121": 0.757,
    "Resnet50": 0.872,
    "Resnet101": 0.891,
    "Resnet152": 0.893,
}


# Fig. 9: validation MSE (mean, std over three runs) of the visuomotor ablation, ResNet-152.
PAPER_ABLATION_MSE = {
    "classification only": (0.0347, 889e-6),
    "no auxiliary task": (0.0348, 150e-6),
    "classification + regression": (0.0353, 326e-6),
    "regression only": (0.0364, 60e-6),
}


PAPER_PEARSON_R = -0.3263


PAPER_PEARSON_P_BELOW = 0.008


PAPER_LOWEST_CELL = (4, 3)  # 1-based, the paper's coordinates (our (3, 2))


PAPER_DENSEST_CELL = (4, 4)  # 1-based


PAPER_WRONG_OBJECT_SHARE = 0.20  # earlier robot study: share of failed grasps that went to a wrong object


_SHORT = {
    "classification only": "cls only",
    "no auxiliary task": "no aux.",
    "classification + regression": "cls + reg",
    "regression only": "reg only",
}
