"""The shared visuomotor model: torchvision's RetinaNet (backbone + FPN P3-P7 + classification and
regression heads, anchors, box coding, focal loss, NMS) with a Transformer language encoder and
the visuomotor head, in one forward pass."""
from __future__ import annotations

import os
import pickle
from dataclasses import dataclass
from typing import Any, Sequence

import torch
import torchvision
from torch import Tensor, nn
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.models.detection.retinanet import RetinaNet, RetinaNetHead
from torchvision.ops import boxes as box_ops
from torchvision.ops.feature_pyramid_network import LastLevelP6P7
from torchvision.ops.misc import FrozenBatchNorm2d

from model.config import ModelConfig
from model.language import LanguageEncoder
from model.visuomotor import VisuomotorHead
from pipeline.common import InputError

RESNETS = ("resnet18", "resnet34", "resnet50", "resnet101", "resnet152")


# ---------------------------------------------------------------------------------------------
# Backbones


def freeze_batchnorm(module: nn.Module) -> nn.Module:
    """Replace every BatchNorm2d by torchvision's FrozenBatchNorm2d with the same statistics
    (what torchvision's detectors do with pretrained weights at batch size 1)."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            frozen = FrozenBatchNorm2d(child.num_features, eps=child.eps)
            with torch.no_grad():
                frozen.weight.copy_(child.weight)
                frozen.bias.copy_(child.bias)
                frozen.running_mean.copy_(child.running_mean)
                frozen.running_var.copy_(child.running_var)
            setattr(module, name, frozen)
        else:
            freeze_batchnorm(child)
    return module


def load_pretrained(net: nn.Module, path: str | os.PathLike) -> None:
    """Load a torchvision classification state dict (e.g. ImageNet weights) into `net`."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as e:
        raise InputError(path, "state dict", f"cannot read: {e}") from e
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise InputError(path, "state dict", f"expected a dict of tensors, got {type(state).__name__}")
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise InputError(path, "state dict", f"does not fit {type(net).__name__}: {e}") from e


def _last_block_per_stride(features: nn.Sequential, strides: Sequence[int]) -> dict[str, tuple[str, int]]:
    """For a sequential feature extractor: the last child at each stride and its channels,
    found by one small dry run (names -> (returned name, channels))."""
    size = 256
    x = torch.zeros(1, 3, size, size)
    found: dict[int, tuple[str, int]] = {}
    was_training = features.training
    features.eval()
    with torch.no_grad():
        for name, child in features.named_children():
            x = child(x)
            stride = size // x.shape[-1]
            if stride in strides:
                found[stride] = (name, x.shape[1])
    features.train(was_training)
    missing = [s for s in strides if s not in found]
    if missing:
        raise ValueError(f"{type(features).__name__}: no layer at strides {missing}")
    return {found[s][0]: (str(i), found[s][1]) for i, s in enumerate(strides)}


def build_backbone(name: str, norm: str = "auto", trainable_layers: int = 5,
                   pretrained: str | os.PathLike | None = None, out_channels: int = 256) -> BackboneWithFPN:
    """A torchvision backbone + FPN giving P3-P7 with `out_channels` each (P6/P7 from C5, as
    RetinaNet's paper). `pretrained`: path to the backbone's torchvision state dict, or None
    (random init). norm 'auto': frozen BN with pretrained weights, trainable BN without."""
    if norm == "auto":
        norm = "frozen" if pretrained else "batch"
    if name in RESNETS:
        net = getattr(torchvision.models, name)(weights=None)
        if pretrained:
            load_pretrained(net, pretrained)
        if norm == "frozen":
            freeze_batchnorm(net)
        # torchvision's _resnet_fpn_extractor, with the FPN width as a parameter: freeze the
        # stages that do not train, return C3-C5.
        train = ["layer4", "layer3", "layer2", "layer1", "conv1"][:trainable_layers]
        if trainable_layers == 5:
            train.append("bn1")
        for pname, p in net.named_parameters():
            if not any(pname.startswith(layer) for layer in train):
                p.requires_grad_(False)
        c3 = net.layer2[-1].conv1.in_channels
        channels = [c3, 2 * c3, 4 * c3]
        return BackboneWithFPN(net, {"layer2": "0", "layer3": "1", "layer4": "2"}, channels, out_channels,
                               extra_blocks=LastLevelP6P7(channels[-1], out_channels))
    if name.startswith("mobilenet") or name == "densenet121":
        if trainable_layers != 5:
            raise ValueError(f"trainable_layers={trainable_layers}: only ResNet backbones can freeze stages")
        net = getattr(torchvision.models, name)(weights=None)
        if pretrained:
            load_pretrained(net, pretrained)
        if norm == "frozen":
            freeze_batchnorm(net)
        features = net.features
        returned = _last_block_per_stride(features, (8, 16, 32))
        return_layers = {k: v[0] for k, v in returned.items()}
        channels = [v[1] for v in returned.values()]
        return BackboneWithFPN(features, return_layers, channels, out_channels,
                               extra_blocks=LastLevelP6P7(channels[-1], out_channels))
    raise ValueError(f"unknown backbone {name!r}")


def build_anchor_generator(sizes: Sequence[float], ratios: Sequence[float], scales: Sequence[float]) -> AnchorGenerator:
    """torchvision's generator with len(ratios) x len(scales) anchors per location on P3-P7."""
    return AnchorGenerator(
        sizes=tuple(tuple(float(s) * float(k) for k in scales) for s in sizes),
        aspect_ratios=(tuple(float(r) for r in ratios),) * len(sizes),
    )


# ---------------------------------------------------------------------------------------------
# The model


@dataclass(frozen=True)
class LossWeights:
    """l1 (SL1 boxes), l2 (focal loss classes), l3 (MSE joints); 0 turns the task off."""

    reg: float = 1.0
    cls: float = 1.0
    vis: float = 1.0


class VisuomotorRetinaNet(RetinaNet):
    """torchvision's RetinaNet plus a language encoder and the visuomotor head.

    forward(images, tokens, token_mask, targets=None, joints=None):
    - training: returns (losses, joints_pred); losses has the unweighted 'reg', 'cls', 'vis' of
      the tasks switched on and their weighted sum 'total'. A task with weight 0 is neither
      computed nor given gradients (its head's parameters have requires_grad False).
    - eval: returns (detections, joints_pred) with torchvision's detections (boxes, scores,
      labels in input-image pixels); joints_pred is None when tokens is None.
    """

    def __init__(self, backbone: nn.Module, num_classes: int, language: LanguageEncoder,
                 visuomotor: VisuomotorHead, anchor_generator: AnchorGenerator,
                 head: RetinaNetHead, input_size: tuple[int, int], size_divisible: int = 32,
                 loss_weights: LossWeights = LossWeights(), class_names: Sequence[str] | None = None,
                 **kwargs: Any):
        w, h = input_size
        # fixed_size: every image is resized to exactly (w, h), so the visuomotor head's dense
        # layer always sees the same number of anchors.
        super().__init__(backbone, num_classes, min_size=h, max_size=max(w, h),
                         anchor_generator=anchor_generator, head=head, fixed_size=(w, h),
                         size_divisible=size_divisible, **kwargs)
        self.language = language
        self.visuomotor = visuomotor
        self.input_size = (w, h)
        self.class_names = tuple(class_names) if class_names is not None else None
        self.set_loss_weights(loss_weights)

    def set_loss_weights(self, weights: LossWeights) -> None:
        """Set the task weights; heads of tasks with weight 0 stop receiving gradients."""
        if weights.reg < 0 or weights.cls < 0 or weights.vis < 0:
            raise ValueError(f"loss weights must be >= 0: {weights}")
        if weights.reg == weights.cls == weights.vis == 0:
            raise ValueError("all loss weights are 0: nothing to train")
        self.loss_weights = weights
        self.head.regression_head.requires_grad_(weights.reg > 0)
        self.head.classification_head.requires_grad_(weights.cls > 0)
        self.language.requires_grad_(weights.vis > 0)
        self.visuomotor.requires_grad_(weights.vis > 0)

    def match(self, targets: list[dict[str, Tensor]], anchors: list[Tensor]) -> list[Tensor]:
        """Anchor -> ground-truth index (-1 background, -2 ignored), torchvision's matcher."""
        matched = []
        for anchors_per_image, t in zip(anchors, targets):
            if t["boxes"].numel() == 0:
                matched.append(torch.full((anchors_per_image.size(0),), -1, dtype=torch.int64,
                                          device=anchors_per_image.device))
            else:
                matched.append(self.proposal_matcher(box_ops.box_iou(t["boxes"], anchors_per_image)))
        return matched

    def forward(self, images: Tensor | list[Tensor], tokens: Tensor | None = None,
                token_mask: Tensor | None = None, targets: list[dict[str, Tensor]] | None = None,
                joints: Tensor | None = None):
        w = self.loss_weights
        detect = not self.training or w.reg > 0 or w.cls > 0
        reach = (not self.training and tokens is not None) or (self.training and w.vis > 0)
        if self.training:
            if detect and targets is None:
                raise ValueError("training with a detection loss needs targets (boxes, labels)")
            if reach and (tokens is None or joints is None):
                raise ValueError("training with the visuomotor loss needs tokens and joints")
            for i, t in enumerate(targets or []):
                b = t["boxes"]
                if b.dim() != 2 or b.shape[-1] != 4:
                    raise ValueError(f"targets[{i}]: boxes of shape {tuple(b.shape)}, expected [N, 4]")
                if (b[:, 2:] <= b[:, :2]).any():
                    raise ValueError(f"targets[{i}]: boxes with non-positive width or height")
        if reach and token_mask is None:
            token_mask = tokens != 0
        original_sizes = [(int(img.shape[-2]), int(img.shape[-1])) for img in images]
        image_list, targets = self.transform(list(images), targets if self.training else None)
        features = list(self.backbone(image_list.tensors).values())

        joints_pred = None
        if reach:
            encoding, mask = self.language(tokens, token_mask)
            joints_pred = self.visuomotor(features, encoding, mask)

        if self.training:
            losses: dict[str, Tensor] = {}
            if detect:
                anchors = self.anchor_generator(image_list, features)
                matched = self.match(targets, anchors)
                outputs: dict[str, Tensor] = {}
                if w.cls > 0:
                    outputs["cls_logits"] = self.head.classification_head(features)
                    losses["cls"] = self.head.classification_head.compute_loss(targets, outputs, matched)
                if w.reg > 0:
                    outputs["bbox_regression"] = self.head.regression_head(features)
                    losses["reg"] = self.head.regression_head.compute_loss(targets, outputs, anchors, matched)
            if reach:
                losses["vis"] = self.visuomotor.compute_loss(joints_pred, joints)
            weight = {"reg": w.reg, "cls": w.cls, "vis": w.vis}
            losses["total"] = sum(weight[k] * v for k, v in losses.items())
            return losses, joints_pred

        head_outputs = self.head(features)
        anchors = self.anchor_generator(image_list, features)
        per_level = [x.size(2) * x.size(3) * self.anchor_generator.num_anchors_per_location()[0] for x in features]
        split_outputs = {k: list(v.split(per_level, dim=1)) for k, v in head_outputs.items()}
        split_anchors = [list(a.split(per_level)) for a in anchors]
        detections = self.postprocess_detections(split_outputs, split_anchors, image_list.image_sizes)
        detections = self.transform.postprocess(detections, image_list.image_sizes, original_sizes)
        return detections, joints_pred


def build_model(config: ModelConfig, pretrained: str | os.PathLike | None = None) -> VisuomotorRetinaNet:
    """The model of `config`; `pretrained` is an optional torchvision backbone state dict."""
    backbone = build_backbone(config.backbone, config.norm, config.trainable_layers, pretrained,
                              config.fpn_channels)
    anchors = build_anchor_generator(config.anchor_sizes, config.anchor_ratios, config.anchor_scales)
    a = config.anchors_per_location
    head = RetinaNetHead(config.fpn_channels, a, config.num_classes)
    head.regression_head._loss_type = "smooth_l1"  # the paper's SL1 (torchvision's default is L1)
    language = LanguageEncoder(config.vocab_size, config.max_tokens, config.d_model, config.heads,
                               config.layers, config.ff_dim, config.dropout)
    visuomotor = VisuomotorHead(config.level_shapes(), config.fpn_channels, a, config.d_model,
                                config.max_tokens, config.visual_nodes, config.semantic_nodes,
                                config.hidden, config.joints, config.fusion, config.pooled_size)
    return VisuomotorRetinaNet(
        backbone, config.num_classes, language, visuomotor, anchors, head,
        input_size=config.input_size, size_divisible=config.size_divisible,
        loss_weights=LossWeights(config.loss_reg, config.loss_cls, config.loss_vis),
        class_names=config.class_names, score_thresh=config.score_thresh,
        nms_thresh=config.nms_thresh, detections_per_img=config.detections_per_img,
        topk_candidates=config.topk_candidates,
    )


def build_baseline_retinanet(config: ModelConfig) -> RetinaNet:
    """A plain torchvision RetinaNet with the same backbone, anchors and input size (benchmarks)."""
    backbone = build_backbone(config.backbone, config.norm, config.trainable_layers, None, config.fpn_channels)
    anchors = build_anchor_generator(config.anchor_sizes, config.anchor_ratios, config.anchor_scales)
    head = RetinaNetHead(config.fpn_channels, config.anchors_per_location, config.num_classes)
    head.regression_head._loss_type = "smooth_l1"
    w, h = config.input_size
    return RetinaNet(backbone, config.num_classes, min_size=h, max_size=max(w, h), anchor_generator=anchors,
                     head=head, fixed_size=(w, h), size_divisible=config.size_divisible)


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
