"""The visuomotor head: visual nodes over the pyramid + semantic nodes over the sentence ->
two dense layers of 900 sigmoid units -> 6 sigmoid joints (normalised to [0, 1]); MSE loss."""

from __future__ import annotations

from collections.abc import Callable
from typing import cast

import torch
from torch import Tensor, nn
from torch.nn import functional as F
from torchvision.models.detection.retinanet import RetinaNetRegressionHead

from model.grounding import CAMERA_FEATURES, glorot_

# Rough scale of each camera number (pixels, rotation, metres), so that they enter near unit size.
CAMERA_SCALE = (1000.0,) * 4 + (1.0,) * 9 + (0.5,) * 3


class VisuomotorHead(nn.Module):
    """Owns the visual-node subnet, the semantic-node layer, the fusion MLP and the MSE loss.

    fusion="paper": the visual nodes of every anchor of every level are flattened, as the paper
    (at 990 x 540 that is ~405k values, so the first dense layer holds ~365M weights).
    fusion="pooled": each FPN level is first average-pooled to at most `pooled_size`, so the
    dense layer's width no longer grows with the image (the cheaper option).
    """

    camera_scale: Tensor  # a buffer (register_buffer in __init__)

    def __init__(
        self,
        level_shapes: list[tuple[int, int]],
        in_channels: int,
        num_anchors: int,
        d_model: int,
        max_tokens: int,
        visual_nodes: int = 4,
        semantic_nodes: int = 4,
        hidden: tuple[int, ...] = (900, 900),
        joints: int = 6,
        fusion: str = "paper",
        pooled_size: tuple[int, int] = (9, 16),
        camera: bool = False,
        norm_layer: Callable[..., nn.Module] | None = None,
    ):
        super().__init__()
        if fusion not in ("paper", "pooled"):
            raise ValueError(f"fusion={fusion!r}: expected 'paper' or 'pooled'")
        self.fusion = fusion
        if fusion == "pooled":
            level_shapes = [(min(h, pooled_size[0]), min(w, pooled_size[1])) for h, w in level_shapes]
        self.level_shapes = cast("list[tuple[int, int]]", [tuple(s) for s in level_shapes])
        # "A conv subnet like the regression subnet": torchvision's, with visual_nodes outputs.
        self.visual = RetinaNetRegressionHead(in_channels, num_anchors, norm_layer=norm_layer)
        if visual_nodes != 4:
            out = nn.Conv2d(in_channels, num_anchors * visual_nodes, 3, padding=1)
            nn.init.normal_(out.weight, std=0.01)
            nn.init.zeros_(cast(Tensor, out.bias))  # Conv2d's default bias=True
            self.visual.bbox_reg = out
        self.visual_nodes = visual_nodes
        self.semantic = nn.Linear(d_model, semantic_nodes)
        n_visual = sum(h * w for h, w in self.level_shapes) * num_anchors * visual_nodes
        n_semantic = max_tokens * semantic_nodes
        self.camera = camera
        self.in_features = n_visual + n_semantic + (CAMERA_FEATURES if camera else 0)
        self.register_buffer("camera_scale", torch.tensor(CAMERA_SCALE), persistent=False)
        layers: list[nn.Module] = []
        width = self.in_features
        for units in hidden:
            layers += [nn.Linear(width, units), nn.Sigmoid()]
            width = units
        layers += [nn.Linear(width, joints), nn.Sigmoid()]
        self.mlp = glorot_(nn.Sequential(*layers))  # Glorot-uniform, zero bias: the original's init

    def visual_features(self, features: list[Tensor]) -> Tensor:
        """[B, n_visual]: the subnet's nodes of every anchor, flattened over all levels."""
        if self.fusion == "pooled":
            features = [F.adaptive_avg_pool2d(f, s) for f, s in zip(features, self.level_shapes)]
        shapes = [tuple(f.shape[-2:]) for f in features]
        if shapes != self.level_shapes:
            raise ValueError(
                f"pyramid levels {shapes} differ from the model's {self.level_shapes}: "
                "images must have the configured input size"
            )
        if self.visual_nodes == 4:
            nodes = self.visual(features)  # [B, sum(HWA), 4], torchvision's layout
        else:
            nodes = torch.cat([self._nodes(f) for f in features], dim=1)
        return nodes.flatten(1)

    def _nodes(self, f: Tensor) -> Tensor:
        x = self.visual.bbox_reg(self.visual.conv(f))
        b, _, h, w = x.shape
        return x.view(b, -1, self.visual_nodes, h, w).permute(0, 3, 4, 1, 2).reshape(b, -1, self.visual_nodes)

    def forward(self, features: list[Tensor], encoding: Tensor, mask: Tensor, camera: Tensor | None = None) -> Tensor:
        """Normalised joints [B, joints] in (0, 1) from the pyramid and the sentence encoding
        (and the camera, for camera=True)."""
        semantic = self.semantic(encoding) * mask[..., None]  # padding contributes nothing
        parts = [self.visual_features(features), semantic.flatten(1)]
        if self.camera:
            if camera is None:
                raise ValueError("this model takes the camera (fx, fy, cx, cy, R, t) of every image")
            parts.append(camera / self.camera_scale)
        return self.mlp(torch.cat(parts, dim=1))

    @staticmethod
    def compute_loss(joints_pred: Tensor, joints_true: Tensor) -> Tensor:
        """MSE on the normalised joints (the paper's primary metric)."""
        return F.mse_loss(joints_pred, joints_true.to(joints_pred.dtype))
