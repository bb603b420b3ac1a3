"""The shared visuomotor model: torchvision's RetinaNet (backbone + FPN P3-P7 + classification and
regression heads, anchors, box coding, focal loss, NMS) with a Transformer language encoder and
the visuomotor head, in one forward pass."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

import torch
from torch import Tensor, nn
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.retinanet import RetinaNet, RetinaNetHead
from torchvision.models.detection.transform import GeneralizedRCNNTransform
from torchvision.ops import boxes as box_ops

from model.config import PRECISION_SCOPES, ModelConfig
from model.detector import (
    SharedTowerHead,
    build_anchor_generator,
    build_backbone,
    build_head,
    head_inputs,
    head_norm_layer,
)
from model.grounding import GroundedReachHead
from model.language import LanguageEncoder
from model.transform import FixedSizeTransform
from model.visuomotor import VisuomotorHead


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
        # RetinaNet's own transform: torchvision's default mean and std, or those of kwargs
        tv = cast(GeneralizedRCNNTransform, self.transform)  # type: ignore[has-type]
        self.transform = FixedSizeTransform((w, h), tv.image_mean, tv.image_std, size_divisible)
        self.language = language
        self.visuomotor = visuomotor
        self.input_size = (w, h)
        self.class_names = tuple(class_names) if class_names is not None else None
        self.set_loss_weights(loss_weights)
        # training steps only (model.training.precision): evaluation and prediction run in float32
        self.train_autocast: torch.dtype | None = None

    def set_loss_weights(self, weights: LossWeights) -> None:
        """Set the task weights; heads of tasks with weight 0 stop receiving gradients."""
        if min(weights.reg, weights.cls, weights.vis, weights.ground) < 0:
            raise ValueError(f"loss weights must be >= 0: {weights}")
        if weights.reg == weights.cls == weights.vis == 0:
            raise ValueError("all loss weights are 0: nothing to train")
        self.loss_weights = weights
        self.head.regression_head.requires_grad_(weights.reg > 0)
        self.head.classification_head.requires_grad_(weights.cls > 0)
        if isinstance(self.head, SharedTowerHead):
            self.head.tower.requires_grad_(weights.reg > 0 or weights.cls > 0)
        self.language.requires_grad_(weights.vis > 0)
        self.visuomotor.requires_grad_(weights.vis > 0)

    def set_training_precision(self, dtype: torch.dtype | None, scope: str = "detector") -> None:
        """Training steps autocast the detector's convolutions to `dtype` (None: float32); scope
        'grounding': the grounded head's conv tower too, where the model has one (fusion grounded)."""
        if scope not in PRECISION_SCOPES:
            raise ValueError(f"precision scope {scope!r}: expected one of {', '.join(PRECISION_SCOPES)}")
        self.train_autocast = dtype
        if self.grounded:
            cast(GroundedReachHead, self.visuomotor).tower_autocast = dtype if scope == "grounding" else None

    def convolutions(self) -> contextlib.AbstractContextManager:
        """Autocast to `train_autocast` around the backbone, FPN and detection heads in training
        (their outputs return to float32: losses, grounding and the visuomotor head stay float32)."""
        if not self.training or self.train_autocast is None:
            return contextlib.nullcontext()
        return torch.autocast(self.backbone_device_type(), dtype=self.train_autocast)

    def backbone_device_type(self) -> str:
        return next(self.backbone.parameters()).device.type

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
    ) -> tuple[Tensor, Tensor | None, Tensor | None, Tensor | None, list[Tensor] | None, Tensor | None]:
        """(normalised joints, grounding logits, cell logits, logits of the class the sentence
        names, the grounding tower's hidden maps, the sentence's own per-level logits where
        sentence_levels_alone trains them; each None where the head has none) from the
        pyramid and the sentence: the
        visuomotor head on its own, so that one image's features serve several sentences.
        class_logits: the detector's, read by the grounded head's class prior."""
        encoding, mask = self.language(tokens, token_mask)
        if not self.grounded:
            return self.visuomotor(features, encoding, mask, camera), None, None, None, None, None
        if anchors is None:
            raise ValueError("the grounded head needs the anchors")
        if self.loss_weights.reg > 0 and regression is not None:
            # the attended box comes from the trained box regression (no gradient into it)
            boxes = torch.stack([self.box_coder.decode_single(r.detach(), a) for r, a in zip(regression, anchors)])
        else:
            boxes = torch.stack(anchors)
        head = cast(GroundedReachHead, self.visuomotor)
        joints, logits, cells, hidden = head(features, encoding, mask, boxes, camera, target_boxes, class_logits)
        named = head.named_class_logits(encoding, mask) if head.named_class is not None else None
        said = head.sentence_level_logits(encoding, mask) if head.sentence_levels_alone else None
        return joints, logits, cells, named, hidden, said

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
        image_list, targets = self.transform(images, targets if self.training else None)
        with self.convolutions():
            features = [f.float() for f in self.backbone(image_list.tensors).values()]
        anchors = self.anchor_generator(image_list, features) if (detect or (reach and self.grounded)) else None

        if self.training:
            losses: dict[str, Tensor] = {}
            outputs: dict[str, Tensor] = {}
            with self.convolutions():
                heads_in = head_inputs(self.head, features) if w.cls > 0 or w.reg > 0 else features
                if w.cls > 0:
                    outputs["cls_logits"] = self.head.classification_head(heads_in).float()
                if w.reg > 0:
                    outputs["bbox_regression"] = self.head.regression_head(heads_in).float()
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
                joints_pred, logits, cell_logits, named, hidden, said = self.reach(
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
                grounded = cast(GroundedReachHead, self.visuomotor)  # where the outputs below are not None
                if cell_logits is not None:
                    if target_cells is None:
                        raise ValueError("training the cell head needs target_cells")
                    losses["cell"] = GroundedReachHead.cell_loss(cell_logits, target_cells)
                if logits is not None and w.ground > 0:
                    # logits come from the grounded head only, which gets anchors; target_boxes checked above
                    assert anchors is not None and target_boxes is not None
                    losses["ground"] = grounded.grounding_loss(logits, anchors, target_boxes)
                    if named is not None:
                        if target_labels is None:
                            raise ValueError("training the class prior needs target_labels")
                        losses["named"] = grounded.named_class_loss(named, target_labels)
                if said is not None:
                    assert target_cells is not None  # the cell head's loss above needs them
                    losses["sentence_level"] = grounded.sentence_level_loss(said, target_cells)
                if hidden is not None and grounded.block_levels:
                    assert anchors is not None  # the grounded head always gets anchors
                    if targets is None or any("levels" not in t for t in targets):
                        raise ValueError("training block_levels needs every target's block levels (targets' 'levels')")
                    losses["level"] = grounded.block_level_loss(
                        hidden, matched if detect else self.match(targets, anchors), [t["levels"] for t in targets]
                    )
                if self.grounded and target_boxes is not None:
                    replay = grounded.replay_loss(target_boxes, camera, joints, target_cells)
                    if replay is not None:
                        losses["replay"] = replay
            weight = {"reg": w.reg, "cls": w.cls, "vis": w.vis, "ground": w.ground, "replay": w.vis, "cell": w.vis}
            weight["level"] = weight["sentence_level"] = w.vis
            weight["named"] = w.ground
            # a Tensor, not sum()'s start 0: at least one task is on (set_loss_weights)
            losses["total"] = cast(Tensor, sum(weight[k] * v for k, v in losses.items()))
            return losses, joints_pred

        head_outputs = self.head(features)
        joints_pred = joints_alt = None
        if reach:
            assert tokens is not None and token_mask is not None  # eval: reach means tokens were given
            regression, class_logits = head_outputs["bbox_regression"], head_outputs["cls_logits"]
            joints_pred, *_ = self.reach(
                features, anchors, regression, tokens, token_mask, camera, class_logits=class_logits
            )
            if alt_tokens is not None:
                alt_mask = alt_tokens != 0 if alt_mask is None else alt_mask
                joints_alt, *_ = self.reach(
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
        config.backbone,
        config.norm,
        config.trainable_layers,
        pretrained,
        config.fpn_channels,
        config.pyramid_levels,
        config.stem,
        config.width,
    )
    anchors = build_anchor_generator(config.anchors.sizes, config.anchors.ratios, config.anchors.scales)
    a = config.anchors_per_location
    head = build_head(config)
    lang, vm, board = config.language, config.visuomotor, config.board
    language = LanguageEncoder(
        config.vocab_size,
        lang.max_tokens,
        lang.d_model,
        lang.heads,
        lang.layers,
        lang.ff_dim,
        lang.dropout,
        lang.padding,
    )
    visuomotor: nn.Module
    if vm.fusion == "grounded":
        visuomotor = GroundedReachHead(
            config.fpn_channels,
            a,
            lang.d_model,
            config.input_size,
            config.image_size,
            hidden=vm.hidden,
            joints=vm.joints,
            camera=vm.camera,
            reach=vm.reach,
            squares=board.squares,
            square_size=board.square_size,
            block_size=board.block_size,
            levels=board.levels,
            teacher_forcing=vm.teacher_forcing,
            feature_dim=vm.feature_dim,
            replay=vm.replay,
            replay_batch=vm.replay_batch,
            norm_layer=head_norm_layer(config.norm),
            num_classes=config.num_classes if config.uses_class_prior else 0,
            decode=vm.decode,
            on_board=vm.on_board,  # the grounded head's alone (check_values: with the camera)
            level_features=vm.level_features,
            block_levels=vm.block_levels,
            sentence_levels=vm.sentence_levels,
            sentence_levels_alone=vm.sentence_levels_alone,
        )
    else:
        visuomotor = VisuomotorHead(
            config.level_shapes(),
            config.fpn_channels,
            a,
            lang.d_model,
            lang.max_tokens,
            vm.visual_nodes,
            vm.semantic_nodes,
            vm.hidden,
            vm.joints,
            vm.fusion,
            vm.pooled_size,
            camera=vm.camera,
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
            config.loss.reg,
            config.loss.cls,
            config.loss.vis,
            config.loss.ground if vm.fusion == "grounded" else 0.0,
        ),
        class_names=config.class_names,
        score_thresh=config.detection.score_thresh,
        nms_thresh=config.detection.nms_thresh,
        detections_per_img=config.detection.detections_per_img,
        topk_candidates=config.detection.topk_candidates,
    )


def build_baseline_retinanet(config: ModelConfig) -> RetinaNet:
    """A plain torchvision RetinaNet with the same backbone, anchors and input size (benchmarks)."""
    backbone = build_backbone(
        config.backbone,
        config.norm,
        config.trainable_layers,
        None,
        config.fpn_channels,
        config.pyramid_levels,
        config.stem,
        config.width,
    )
    anchors = build_anchor_generator(config.anchors.sizes, config.anchors.ratios, config.anchors.scales)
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
