"""RetinaNet's parts as the model builds them from torchvision's: ResNet backbones (with the
resnet10 variant) and their feature pyramid, the norms (frozen batch norm or GroupNorm), the
anchor generator and the classification (focal loss) and smooth-L1 regression heads."""

from __future__ import annotations

import os
import pickle
from collections.abc import Callable, Sequence
from typing import Any, cast

import torch
import torchvision
from torch import nn
from torchvision.models.detection._utils import _box_loss
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.models.detection.retinanet import (
    RetinaNetClassificationHead,
    RetinaNetHead,
    RetinaNetRegressionHead,
)
from torchvision.ops.feature_pyramid_network import ExtraFPNBlock, LastLevelP6P7
from torchvision.ops.misc import FrozenBatchNorm2d

from core.errors import InputError
from model.config import RESNET_WIDTH, RESNETS, ModelConfig
from model.pooling import StemMaxPool2d, StemPoolReLU

# resnet10: torchvision's ResNet with one BasicBlock per stage (no torchvision weights: from scratch)
RESNET_LAYERS = {"resnet10": [1, 1, 1, 1]}


def resnet(name: str, width: int = RESNET_WIDTH, **kwargs: Any) -> nn.Module:
    """A torchvision ResNet by name, random weights (resnet10 from torchvision's ResNet class);
    `width` other than torchvision's 64 as `narrowed` makes it."""
    if name in RESNET_LAYERS:
        from torchvision.models.resnet import BasicBlock, ResNet

        net = ResNet(BasicBlock, RESNET_LAYERS[name], **kwargs)
    else:
        net = getattr(torchvision.models, name)(weights=None, **kwargs)
    return net if width == RESNET_WIDTH else narrowed(net, width)


def narrowed(net: nn.Module, width: int) -> nn.Module:
    """`net` (a torchvision ResNet) rebuilt `width` channels wide after the stem, doubled at each
    later stage as torchvision's 64 are: the same blocks per stage through torchvision's own
    `_make_layer`, initialised as its constructor initialises them. Fewer multiply-adds by about
    (width / 64) ** 2 (issue 19: the backbone is ~75 % of the CPU profile's convolution FLOPs)."""
    r = cast(Any, net)
    block = type(r.layer1[0])
    blocks = [len(r.layer1), len(r.layer2), len(r.layer3), len(r.layer4)]
    r.inplanes = width
    r.conv1 = nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False)
    r.bn1 = r._norm_layer(width)
    for i, (count, stride) in enumerate(zip(blocks, (1, 2, 2, 2))):
        setattr(r, f"layer{i + 1}", r._make_layer(block, width * 2**i, count, stride=stride))
    r.fc = nn.Linear(width * 8 * block.expansion, r.fc.out_features)
    for m in net.modules():  # torchvision's ResNet.__init__ (zero_init_residual off)
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
            nn.init.constant_(m.weight, 1)
            nn.init.constant_(m.bias, 0)
    return net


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
    """GroupNorm with 32 groups (fewer where the channels do not divide, and at least 2 channels a
    group, so that a narrow layer's norm is no instance norm): batch-size independent."""
    groups = min(GROUPS, max(1, channels // 2))
    while channels % groups:
        groups //= 2
    return nn.GroupNorm(groups, channels)


def head_norm_layer(norm: str) -> Callable[[int], nn.Module] | None:
    """The norm layer of the detection heads: GroupNorm for norm='group', none otherwise (torchvision's
    RetinaNet v1 heads)."""
    return group_norm if norm == "group" else None


PATCH = 4  # the patch stem's kernel and stride: C1 at the resnet stem's stride 4 (conv 2 x max-pool 2)


def patch_stem(net: nn.Module) -> nn.Module:
    """`net` (a torchvision ResNet) with its stem as one 4 x 4 stride-4 convolution onto conv1's
    channels and no max-pool: ~1/12 of the 7 x 7 convolution's multiply-adds at stride 2, and
    neither the max-pool nor its backward (issue 19: ~21 % of the CPU profile's step)."""
    resnet_net = cast(Any, net)
    conv = nn.Conv2d(3, resnet_net.conv1.out_channels, kernel_size=PATCH, stride=PATCH, bias=False)
    nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")  # as torchvision's ResNet
    resnet_net.conv1 = conv
    resnet_net.maxpool = nn.Identity()
    return net


def build_backbone(
    name: str,
    norm: str = "auto",
    trainable_layers: int = 5,
    pretrained: str | os.PathLike | None = None,
    out_channels: int = 256,
    levels: int = 5,
    stem: str = "resnet",
    width: int = RESNET_WIDTH,
) -> BackboneWithFPN:
    """A torchvision backbone + FPN giving P3-P7 with `out_channels` each (P6/P7 from C5, as
    RetinaNet's paper). `pretrained`: path to the backbone's torchvision state dict, or None
    (random init). `levels` 3 gives P3-P5 only. norm 'auto': frozen BN with pretrained weights, trainable BN without;
    'group': GroupNorm everywhere (ResNets; the from-scratch recipe, independent of the batch).
    `stem` 'patch': a ResNet's stem as `patch_stem` makes it, else torchvision's with its ReLU and
    max-pool as `StemPoolReLU` of a `StemMaxPool2d` (the same bits, faster on the CPU); `width`: a
    ResNet's channels after the stem (`narrowed`)."""
    if norm == "auto":
        norm = "frozen" if pretrained else "batch"
    if norm == "group" and name not in RESNETS:
        raise ValueError(f"norm 'group' is available for ResNet backbones, not {name!r}")
    if stem != "resnet" and name not in RESNETS:
        raise ValueError(f"stem {stem!r} is available for ResNet backbones, not {name!r}")
    if width != RESNET_WIDTH and name not in RESNETS:
        raise ValueError(f"width {width} is available for ResNet backbones, not {name!r}")
    if width != RESNET_WIDTH and pretrained:
        raise ValueError(f"width {width} has no pretrained weights: torchvision's are {RESNET_WIDTH} wide")
    if stem == "patch" and pretrained:
        raise ValueError("stem 'patch' has no pretrained weights: torchvision's are the 7 x 7 stem's")
    if name in RESNETS:
        kwargs = {"norm_layer": group_norm} if norm == "group" else {}
        net = resnet(name, width, **kwargs)
        if stem == "patch":
            patch_stem(net)
        else:
            r = cast(Any, net)
            m = r.maxpool  # torchvision's nn.MaxPool2d(3, 2, 1) after its ReLU; no parameters
            r.relu = nn.Identity()  # the stem's only use of it (each block has its own)
            r.maxpool = StemPoolReLU(StemMaxPool2d(m.kernel_size, m.stride, m.padding))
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
        c3 = 2 * width * cast(Any, net).layer2[-1].expansion  # layer2 (C3) of every torchvision ResNet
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


def sigmoid_focal_loss_by_log(inputs: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25) -> torch.Tensor:
    """torchvision.ops.sigmoid_focal_loss (gamma 2, reduction none) with the cross-entropy's
    softplus term as log(1 + exp(-|x|)): PyTorch's CPU log1p, which binary_cross_entropy_with_logits
    uses, is a scalar loop (6.5 ms for a batch's 967,680 logits here; log 1.1 ms). log(1 + e)
    differs from log1p(e) by at most float32's half ulp of 1 (6e-8), a loss term's rounding aside."""
    p = torch.sigmoid(inputs)
    ce = inputs.clamp(min=0) - inputs * targets + torch.log(1 + torch.exp(-inputs.abs()))
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return alpha_t * ce * (1 - p_t) ** 2


class BatchedFocalClassificationHead(RetinaNetClassificationHead):
    """torchvision's classification head whose focal loss is computed for the whole batch at once
    (sigmoid_focal_loss_by_log): each image's sum over its valid anchors divided by its
    foreground count, averaged over the images, as torchvision's loss is."""

    def compute_loss(self, targets, head_outputs, matched_idxs):
        logits = head_outputs["cls_logits"]  # [B, anchors, classes]
        matched = torch.stack(matched_idxs)
        foreground = matched >= 0
        image, anchor = torch.where(foreground)  # image-major, as the concatenation below
        labels = torch.cat([t["labels"][m[f]] for t, m, f in zip(targets, matched_idxs, foreground)])
        onehot = torch.zeros_like(logits)
        onehot[image, anchor, labels] = 1.0
        valid = (matched != self.BETWEEN_THRESHOLDS)[..., None]
        loss = torch.where(valid, sigmoid_focal_loss_by_log(logits, onehot), 0.0).sum((1, 2))
        return (loss / foreground.sum(1).clamp(min=1)).sum() / len(targets)


class SharedTowerHead(RetinaNetHead):
    """torchvision's RetinaNet head with one conv tower for both sub-heads: the classification
    head's tower (its initialisation) computed once per level, then each sub-head's output conv.
    Half the head's tower convolutions of torchvision's two towers; the sub-heads keep their
    losses and outputs (their `conv` is the identity)."""

    def __init__(self, head: RetinaNetHead) -> None:
        nn.Module.__init__(self)  # not RetinaNetHead's: `head` brings the sub-heads, built and initialised
        self.tower = head.classification_head.conv
        self.classification_head, self.regression_head = head.classification_head, head.regression_head
        self.classification_head.conv = nn.Identity()
        self.regression_head.conv = nn.Identity()

    def tower_features(self, x: list[torch.Tensor]) -> list[torch.Tensor]:
        """The shared tower's maps of each pyramid level: both sub-heads' input."""
        return [self.tower(f) for f in x]

    def forward(self, x: list[torch.Tensor]) -> dict[str, torch.Tensor]:
        t = self.tower_features(x)
        return {"cls_logits": self.classification_head(t), "bbox_regression": self.regression_head(t)}


def head_inputs(head: RetinaNetHead, features: list[torch.Tensor]) -> list[torch.Tensor]:
    """What the sub-heads take: the shared tower's maps (SharedTowerHead), else the pyramid."""
    return head.tower_features(features) if isinstance(head, SharedTowerHead) else features


def build_head(config: ModelConfig) -> RetinaNetHead:
    """torchvision's RetinaNet head (GroupNorm with norm='group') with the configured smooth L1;
    `focal_loss` 'batched': BatchedFocalClassificationHead, with torchvision's head's initial
    weights; `head_tower` 'shared': one tower for both sub-heads (SharedTowerHead)."""
    norm_layer = head_norm_layer(config.norm)
    head = RetinaNetHead(config.fpn_channels, config.anchors_per_location, config.num_classes, norm_layer=norm_layer)
    if config.focal_loss == "batched":
        with torch.random.fork_rng(devices=[]):  # the RNG's later draws stay torchvision's head's
            batched = BatchedFocalClassificationHead(
                config.fpn_channels, config.anchors_per_location, config.num_classes, norm_layer=norm_layer
            )
        batched.load_state_dict(head.classification_head.state_dict())
        head.classification_head = batched
    head.regression_head = SmoothL1RegressionHead(
        config.fpn_channels, config.anchors_per_location, config.smooth_l1_beta, norm_layer
    )
    if config.head_depth < 4:  # torchvision builds 4 conv layers; keep the first head_depth
        for sub in (head.classification_head, head.regression_head):
            sub.conv = nn.Sequential(*list(sub.conv)[: config.head_depth])
    return SharedTowerHead(head) if config.head_tower == "shared" else head


# ---------------------------------------------------------------------------------------------
# The model
