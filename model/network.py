"""The shared visuomotor model: torchvision's RetinaNet (backbone + FPN P3-P7 + classification and
regression heads, anchors, box coding, focal loss, NMS) with a Transformer language encoder and
the visuomotor head, in one forward pass."""

from __future__ import annotations

import os
import pickle
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, cast

import torch
import torchvision
from torch import Tensor, nn
from torchvision.models.detection._utils import _box_loss
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.models.detection.retinanet import RetinaNet, RetinaNetHead, RetinaNetRegressionHead
from torchvision.ops import boxes as box_ops
from torchvision.ops.feature_pyramid_network import ExtraFPNBlock, LastLevelP6P7
from torchvision.ops.misc import FrozenBatchNorm2d

from core.errors import InputError
from model.config import ModelConfig
from model.grounding import GroundedReachHead
from model.language import LanguageEncoder
from model.visuomotor import VisuomotorHead

RESNETS = ("resnet10", "resnet18", "resnet34", "resnet50", "resnet101", "resnet152")
# resnet10: torchvision's ResNet with one BasicBlock per stage (no torchvision weights: from scratch)
RESNET_LAYERS = {"resnet10": [1, 1, 1, 1]}


def resnet(name: str, **kwargs: Any) -> nn.Module:
    """A torchvision ResNet by name, random weights (resnet10 from torchvision's ResNet class)."""
    if name in RESNET_LAYERS:
        from torchvision.models.resnet import BasicBlock, ResNet

        return ResNet(BasicBlock, RESNET_LAYERS[name], **kwargs)
    return getattr(torchvision.models, name)(weights=None, **kwargs)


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


class NoExtraLevels(ExtraFPNBlock):
    """No levels above P5: the pyramid is P3-P5 (blocks are far smaller than P6/P7's anchors)."""

    def forward(self, results, x, names):
        return results, names


def extra_levels(levels: int, in_channels: int, out_channels: int) -> ExtraFPNBlock:
    """P6 and P7 from C5 (RetinaNet) for 5 levels, none for 3."""
    return LastLevelP6P7(in_channels, out_channels) if levels == 5 else NoExtraLevels()


GROUPS = 32  # GroupNorm groups (Wu & He 2018's default)


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with 32 groups (fewer where the channels do not divide): batch-size independent."""
    groups = GROUPS
    while channels % groups:
        groups //= 2
    return nn.GroupNorm(groups, channels)


def head_norm_layer(norm: str) -> Callable[[int], nn.Module] | None:
    """The norm layer of the detection heads: GroupNorm for norm='group', none otherwise (torchvision's
    RetinaNet v1 heads)."""
    return group_norm if norm == "group" else None


def build_backbone(
    name: str,
    norm: str = "auto",
    trainable_layers: int = 5,
    pretrained: str | os.PathLike | None = None,
    out_channels: int = 256,
    levels: int = 5,
) -> BackboneWithFPN:
    """A torchvision backbone + FPN giving P3-P7 with `out_channels` each (P6/P7 from C5, as
    RetinaNet's paper). `pretrained`: path to the backbone's torchvision state dict, or None
    (random init). `levels` 3 gives P3-P5 only. norm 'auto': frozen BN with pretrained weights, trainable BN without;
    'group': GroupNorm everywhere (ResNets; the from-scratch recipe, independent of the batch)."""
    if norm == "auto":
        norm = "frozen" if pretrained else "batch"
    if norm == "group" and name not in RESNETS:
        raise ValueError(f"norm 'group' is available for ResNet backbones, not {name!r}")
    if name in RESNETS:
        kwargs = {"norm_layer": group_norm} if norm == "group" else {}
        net = resnet(name, **kwargs)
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
        c3 = 128 * cast(Any, net).layer2[-1].expansion  # layer2 (C3) of every torchvision ResNet
        channels = [c3, 2 * c3, 4 * c3]
        return BackboneWithFPN(
            net,
            {"layer2": "0", "layer3": "1", "layer4": "2"},
            channels,
            out_channels,
            extra_blocks=extra_levels(levels, channels[-1], out_channels),
            norm_layer=group_norm if norm == "group" else None,
        )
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
        return BackboneWithFPN(
            features,
            return_layers,
            channels,
            out_channels,
            extra_blocks=extra_levels(levels, channels[-1], out_channels),
        )
    raise ValueError(f"unknown backbone {name!r}")


def build_anchor_generator(sizes: Sequence[float], ratios: Sequence[float], scales: Sequence[float]) -> AnchorGenerator:
    """torchvision's generator with len(ratios) x len(scales) anchors per location, one size per
    pyramid level from P3."""
    return AnchorGenerator(
        sizes=tuple(tuple(float(s) * float(k) for k in scales) for s in sizes),
        aspect_ratios=(tuple(float(r) for r in ratios),) * len(sizes),
    )


class SmoothL1RegressionHead(RetinaNetRegressionHead):
    """torchvision's regression head with smooth L1 of a chosen beta (keras-retinanet: sigma 3,
    i.e. beta 1/9; torchvision's smooth_l1 fixes beta at 1)."""

    def __init__(self, in_channels: int, num_anchors: int, beta: float = 1.0 / 9.0, norm_layer: Any = None):
        super().__init__(in_channels, num_anchors, norm_layer=norm_layer)
        self._loss_type = "smooth_l1"
        self.beta = float(beta)

    def compute_loss(self, targets, head_outputs, anchors, matched_idxs):
        losses = []
        for t, reg, a, m in zip(targets, head_outputs["bbox_regression"], anchors, matched_idxs):
            fg = torch.where(m >= 0)[0]
            loss = _box_loss("smooth_l1", self.box_coder, a[fg], t["boxes"][m[fg]], reg[fg], {"beta": self.beta})
            losses.append(loss / max(1, fg.numel()))
        return sum(losses) / max(1, len(targets))


def build_head(config: ModelConfig) -> RetinaNetHead:
    """torchvision's RetinaNet head (GroupNorm with norm='group') with the configured smooth L1."""
    norm_layer = head_norm_layer(config.norm)
    head = RetinaNetHead(config.fpn_channels, config.anchors_per_location, config.num_classes, norm_layer=norm_layer)
    head.regression_head = SmoothL1RegressionHead(
        config.fpn_channels, config.anchors_per_location, config.smooth_l1_beta, norm_layer
    )
    if config.head_depth < 4:  # torchvision builds 4 conv layers; keep the first head_depth
        for sub in (head.classification_head, head.regression_head):
            sub.conv = nn.Sequential(*list(sub.conv)[: config.head_depth])
    return head


# ---------------------------------------------------------------------------------------------
# The model


@dataclass(frozen=True)
class LossWeights:
    """l1 (SL1 boxes), l2 (focal loss classes), l3 (MSE joints); 0 turns the task off."""

    reg: float = 1.0
    cls: float = 1.0
    vis: float = 1.0
    ground: float = 0.0  # grounding loss of the grounded head (fusion 'grounded' only)


class VisuomotorRetinaNet(RetinaNet):
    """torchvision's RetinaNet plus a language encoder and the visuomotor head.

    forward(images, tokens, token_mask, targets=None, joints=None):
    - training: returns (losses, joints_pred); losses has the unweighted 'reg', 'cls', 'vis' of
      the tasks switched on and their weighted sum 'total'. A task with weight 0 is neither
      computed nor given gradients (its head's parameters have requires_grad False).
    - eval: returns (detections, joints_pred) with torchvision's detections (boxes, scores,
      labels in input-image pixels); joints_pred is None when tokens is None.
    """

    def __init__(
        self,
        backbone: nn.Module,
        num_classes: int,
        language: LanguageEncoder,
        visuomotor: VisuomotorHead | GroundedReachHead,
        anchor_generator: AnchorGenerator,
        head: RetinaNetHead,
        input_size: tuple[int, int],
        size_divisible: int = 32,
        loss_weights: LossWeights = LossWeights(),
        class_names: Sequence[str] | None = None,
        **kwargs: Any,
    ):
        w, h = input_size
        # fixed_size: every image is resized to exactly (w, h), so the visuomotor head's dense
        # layer always sees the same number of anchors.
        super().__init__(
            backbone,
            num_classes,
            min_size=h,
            max_size=max(w, h),
            anchor_generator=anchor_generator,
            head=head,
            fixed_size=(w, h),
            size_divisible=size_divisible,
            **kwargs,
        )
        self.language = language
        self.visuomotor = visuomotor
        self.input_size = (w, h)
        self.class_names = tuple(class_names) if class_names is not None else None
        self.set_loss_weights(loss_weights)

    def set_loss_weights(self, weights: LossWeights) -> None:
        """Set the task weights; heads of tasks with weight 0 stop receiving gradients."""
        if min(weights.reg, weights.cls, weights.vis, weights.ground) < 0:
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
                matched.append(
                    torch.full((anchors_per_image.size(0),), -1, dtype=torch.int64, device=anchors_per_image.device)
                )
            else:
                matched.append(self.proposal_matcher(box_ops.box_iou(t["boxes"], anchors_per_image)))
        return matched

    @property
    def grounded(self) -> bool:
        return isinstance(self.visuomotor, GroundedReachHead)

    def reach(
        self,
        features: list[Tensor],
        anchors: list[Tensor] | None,
        regression: Tensor | None,
        tokens: Tensor,
        token_mask: Tensor,
        camera: Tensor | None = None,
        target_boxes: Tensor | None = None,
        class_logits: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None, Tensor | None, Tensor | None]:
        """(normalised joints, grounding logits, cell logits, logits of the class the sentence
        names; each None where the head has none) from the pyramid and the sentence: the
        visuomotor head on its own, so that one image's features serve several sentences.
        class_logits: the detector's, read by the grounded head's class prior."""
        encoding, mask = self.language(tokens, token_mask)
        if not self.grounded:
            return self.visuomotor(features, encoding, mask, camera), None, None, None
        if anchors is None:
            raise ValueError("the grounded head needs the anchors")
        if self.loss_weights.reg > 0 and regression is not None:
            # the attended box comes from the trained box regression (no gradient into it)
            boxes = torch.stack([self.box_coder.decode_single(r.detach(), a) for r, a in zip(regression, anchors)])
        else:
            boxes = torch.stack(anchors)
        head = cast(GroundedReachHead, self.visuomotor)
        joints, logits, cells = head(features, encoding, mask, boxes, camera, target_boxes, class_logits)
        named = head.named_class_logits(encoding, mask) if head.named_class is not None else None
        return joints, logits, cells, named

    def forward(
        self,
        images: Tensor | list[Tensor],
        tokens: Tensor | None = None,
        token_mask: Tensor | None = None,
        targets: list[dict[str, Tensor]] | None = None,
        joints: Tensor | None = None,
        camera: Tensor | None = None,
        target_boxes: Tensor | None = None,
        alt_tokens: Tensor | None = None,
        alt_mask: Tensor | None = None,
        target_cells: Tensor | None = None,
        target_labels: Tensor | None = None,
    ):
        """Training: (losses, joints). Eval: (detections, joints) or, with alt_tokens, (detections,
        joints, joints for alt_tokens) from the same image features (the shuffled-sentence control)."""
        w = self.loss_weights
        detect = not self.training or w.reg > 0 or w.cls > 0
        reach = (not self.training and tokens is not None) or (self.training and w.vis > 0)
        if self.training:
            if detect and targets is None:
                raise ValueError("training with a detection loss needs targets (boxes, labels)")
            if reach and (tokens is None or joints is None):
                raise ValueError("training with the visuomotor loss needs tokens and joints")
            if reach and self.grounded and w.ground > 0 and target_boxes is None:
                raise ValueError("training the grounded head needs target_boxes")
            for i, t in enumerate(targets or []):
                b = t["boxes"]
                if b.dim() != 2 or b.shape[-1] != 4:
                    raise ValueError(f"targets[{i}]: boxes of shape {tuple(b.shape)}, expected [N, 4]")
                if (b[:, 2:] <= b[:, :2]).any():
                    raise ValueError(f"targets[{i}]: boxes with non-positive width or height")
        if reach and token_mask is None:
            assert tokens is not None  # reach needs tokens (checked above in training; its condition in eval)
            token_mask = tokens != 0
        original_sizes = [(int(img.shape[-2]), int(img.shape[-1])) for img in images]
        image_list, targets = self.transform(list(images), targets if self.training else None)
        features = list(self.backbone(image_list.tensors).values())
        anchors = self.anchor_generator(image_list, features) if (detect or (reach and self.grounded)) else None

        if self.training:
            losses: dict[str, Tensor] = {}
            outputs: dict[str, Tensor] = {}
            if w.cls > 0:
                outputs["cls_logits"] = self.head.classification_head(features)
            if w.reg > 0:
                outputs["bbox_regression"] = self.head.regression_head(features)
            if detect:
                assert anchors is not None  # computed whenever detect
                matched = self.match(targets, anchors)
                if w.cls > 0:
                    losses["cls"] = self.head.classification_head.compute_loss(targets, outputs, matched)
                if w.reg > 0:
                    losses["reg"] = self.head.regression_head.compute_loss(targets, outputs, anchors, matched)
            joints_pred = None
            if reach:
                assert tokens is not None and token_mask is not None and joints is not None  # checked and set above
                joints_pred, logits, cell_logits, named = self.reach(
                    features,
                    anchors,
                    outputs.get("bbox_regression"),
                    tokens,
                    token_mask,
                    camera,
                    target_boxes,
                    outputs.get("cls_logits"),
                )
                losses["vis"] = self.visuomotor.compute_loss(joints_pred, joints)
                if cell_logits is not None:
                    if target_cells is None:
                        raise ValueError("training the cell head needs target_cells")
                    losses["cell"] = GroundedReachHead.cell_loss(cell_logits, target_cells)
                if logits is not None and w.ground > 0:
                    # logits come from the grounded head only, which gets anchors; target_boxes checked above
                    assert anchors is not None and target_boxes is not None
                    grounded = cast(GroundedReachHead, self.visuomotor)
                    losses["ground"] = grounded.grounding_loss(logits, anchors, target_boxes)
                    if named is not None:
                        if target_labels is None:
                            raise ValueError("training the class prior needs target_labels")
                        losses["named"] = grounded.named_class_loss(named, target_labels)
                if self.grounded and target_boxes is not None:
                    replay = cast(GroundedReachHead, self.visuomotor).replay_loss(
                        target_boxes, camera, joints, target_cells
                    )
                    if replay is not None:
                        losses["replay"] = replay
            weight = {"reg": w.reg, "cls": w.cls, "vis": w.vis, "ground": w.ground, "replay": w.vis, "cell": w.vis}
            weight["named"] = w.ground
            # a Tensor, not sum()'s start 0: at least one task is on (set_loss_weights)
            losses["total"] = cast(Tensor, sum(weight[k] * v for k, v in losses.items()))
            return losses, joints_pred

        head_outputs = self.head(features)
        joints_pred = joints_alt = None
        if reach:
            assert tokens is not None and token_mask is not None  # eval: reach means tokens were given
            regression, class_logits = head_outputs["bbox_regression"], head_outputs["cls_logits"]
            joints_pred, _, _, _ = self.reach(
                features, anchors, regression, tokens, token_mask, camera, class_logits=class_logits
            )
            if alt_tokens is not None:
                alt_mask = alt_tokens != 0 if alt_mask is None else alt_mask
                joints_alt, _, _, _ = self.reach(
                    features, anchors, regression, alt_tokens, alt_mask, camera, class_logits=class_logits
                )
        per_level = [x.size(2) * x.size(3) * self.anchor_generator.num_anchors_per_location()[0] for x in features]
        split_outputs = {k: list(v.split(per_level, dim=1)) for k, v in head_outputs.items()}
        assert anchors is not None  # eval always detects
        split_anchors = [list(a.split(per_level)) for a in anchors]
        detections = self.postprocess_detections(split_outputs, split_anchors, image_list.image_sizes)
        detections = self.transform.postprocess(detections, image_list.image_sizes, original_sizes)
        if alt_tokens is not None:
            return detections, joints_pred, joints_alt
        return detections, joints_pred


def build_model(config: ModelConfig, pretrained: str | os.PathLike | None = None) -> VisuomotorRetinaNet:
    """The model of `config`; `pretrained` is an optional torchvision backbone state dict."""
    backbone = build_backbone(
        config.backbone, config.norm, config.trainable_layers, pretrained, config.fpn_channels, config.pyramid_levels
    )
    anchors = build_anchor_generator(config.anchor_sizes, config.anchor_ratios, config.anchor_scales)
    a = config.anchors_per_location
    head = build_head(config)
    language = LanguageEncoder(
        config.vocab_size, config.max_tokens, config.d_model, config.heads, config.layers, config.ff_dim, config.dropout
    )
    visuomotor: nn.Module
    if config.fusion == "grounded":
        visuomotor = GroundedReachHead(
            config.fpn_channels,
            a,
            config.d_model,
            config.input_size,
            config.image_size,
            hidden=config.hidden,
            joints=config.joints,
            camera=config.camera,
            reach=config.reach,
            squares=config.squares,
            square_size=config.square_size,
            block_size=config.block_size,
            levels=config.levels,
            teacher_forcing=config.teacher_forcing,
            feature_dim=config.feature_dim,
            replay=config.replay,
            replay_batch=config.replay_batch,
            norm_layer=head_norm_layer(config.norm),
            num_classes=config.num_classes if config.uses_class_prior else 0,
            decode=config.decode,
        )
    else:
        visuomotor = VisuomotorHead(
            config.level_shapes(),
            config.fpn_channels,
            a,
            config.d_model,
            config.max_tokens,
            config.visual_nodes,
            config.semantic_nodes,
            config.hidden,
            config.joints,
            config.fusion,
            config.pooled_size,
            camera=config.camera,
            norm_layer=head_norm_layer(config.norm),
        )
    return VisuomotorRetinaNet(
        backbone,
        config.num_classes,
        language,
        visuomotor,
        anchors,
        head,
        input_size=config.input_size,
        size_divisible=config.size_divisible,
        loss_weights=LossWeights(
            config.loss_reg,
            config.loss_cls,
            config.loss_vis,
            config.loss_ground if config.fusion == "grounded" else 0.0,
        ),
        class_names=config.class_names,
        score_thresh=config.score_thresh,
        nms_thresh=config.nms_thresh,
        detections_per_img=config.detections_per_img,
        topk_candidates=config.topk_candidates,
    )


def build_baseline_retinanet(config: ModelConfig) -> RetinaNet:
    """A plain torchvision RetinaNet with the same backbone, anchors and input size (benchmarks)."""
    backbone = build_backbone(
        config.backbone, config.norm, config.trainable_layers, None, config.fpn_channels, config.pyramid_levels
    )
    anchors = build_anchor_generator(config.anchor_sizes, config.anchor_ratios, config.anchor_scales)
    head = build_head(config)
    w, h = config.input_size
    return RetinaNet(
        backbone,
        config.num_classes,
        min_size=h,
        max_size=max(w, h),
        anchor_generator=anchors,
        head=head,
        fixed_size=(w, h),
        size_divisible=config.size_divisible,
    )


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
