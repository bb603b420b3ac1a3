"""The visuomotor network: shapes, task switches, language padding, config and checkpoints."""

from __future__ import annotations

import pytest
import torch
import torchvision
from torch.nn import functional as F

from core.blocks import CLASS_NAMES
from core.errors import InputError
from model.checkpoint import encode, load, save_model
from model.config import ConfigError, ModelConfig, config_from_params
from model.detector import build_backbone
from model.network import LossWeights, build_model
from model.vocab import Tokenizer
from tests.fixtures.project import BOARD, PARAMS, merged, tiny_config

SIZE = (248, 136)  # (W, H): tiny, so the tests stay fast on two shared cores


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def tiny(**kw) -> ModelConfig:
    return tiny_config(**{"input_size": SIZE, "vocab_size": 12, "max_tokens": 8, **kw})


def batch(n: int = 2, size: tuple[int, int] = SIZE, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    w, h = size
    images = torch.rand(n, 3, h, w, generator=g)
    tokens = torch.tensor([[2, 3, 4, 0, 0], [5, 6, 7, 8, 9]][:n])
    targets = [
        {"boxes": torch.tensor([[10.0, 20.0, 60.0, 70.0], [100.0, 30.0, 140.0, 90.0]]), "labels": torch.tensor([1, 9])}
        for _ in range(n)
    ]
    targets[-1] = {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.long)}  # no visible block
    joints = torch.rand(n, 6, generator=g)
    return images, tokens, tokens != 0, targets, joints


@pytest.mark.parametrize("backbone", ["resnet18", "mobilenet_v3_large"])
def test_output_shapes(backbone):
    torch.manual_seed(0)
    cfg = tiny(backbone=backbone)
    model = build_model(cfg)
    images, tokens, mask, targets, joints = batch()
    # The analytic pyramid shapes (they size the dense layer) are the backbone's real ones.
    features = model.backbone(model.transform(list(images))[0].tensors)
    assert [tuple(f.shape[-2:]) for f in features.values()] == cfg.level_shapes()
    assert all(f.shape[1] == 256 for f in features.values())
    assert model.anchor_generator.num_anchors_per_location() == [9] * 5

    model.train()
    losses, pred = model(images, tokens, mask, targets, joints)
    assert set(losses) == {"reg", "cls", "vis", "total"}
    assert all(v.dim() == 0 and torch.isfinite(v) for v in losses.values())
    assert torch.allclose(losses["total"], losses["reg"] + losses["cls"] + losses["vis"])
    assert pred.shape == (2, 6)

    model.eval()
    with torch.no_grad():
        detections, pred = model(images, tokens, mask)
    assert pred.shape == (2, 6) and ((pred > 0) & (pred < 1)).all()
    assert len(detections) == 2
    for det in detections:
        assert det["boxes"].shape[1] == 4 and det["scores"].shape == det["labels"].shape
        assert det["boxes"].shape[0] == det["scores"].shape[0] <= cfg.detection.detections_per_img
    with torch.no_grad():
        detections, pred = model(images)  # detection only: no sentence, no joints
    assert pred is None and len(detections) == 2


def test_detections_come_back_in_input_pixels():
    """Images of another size are resized to the model's input size and the detections mapped
    back; a low score threshold makes some appear."""
    torch.manual_seed(0)
    model = build_model(tiny(score_thresh=0.0, detections_per_img=50)).eval()
    images = torch.rand(1, 3, 272, 496)  # twice the input size
    with torch.no_grad():
        det, pred = model(images, torch.tensor([[2, 3]]))
    boxes = det[0]["boxes"]
    assert boxes.shape == (50, 4) and pred.shape == (1, 6)
    assert boxes[:, 2].max() <= 496 and boxes[:, 3].max() <= 272 and boxes[:, 2].max() > 248


HEADS = {
    "reg": lambda m: [m.head.regression_head],
    "cls": lambda m: [m.head.classification_head],
    "vis": lambda m: [m.visuomotor, m.language],
}


@pytest.mark.parametrize("off", ["reg", "cls", "vis"])
def test_zero_weight_turns_a_task_off(off):
    torch.manual_seed(0)
    weights = {"loss_reg": 1.0, "loss_cls": 1.0, "loss_vis": 1.0, f"loss_{off}": 0.0}
    model = build_model(tiny(**weights)).train()
    images, tokens, mask, targets, joints = batch()
    # The bounded box must hit an anchor so that the regression loss is non-zero.
    losses, _ = model(images, tokens, mask, targets, joints)
    assert off not in losses and set(losses) == {"reg", "cls", "vis", "total"} - {off}
    losses["total"].backward()
    for name, parts in HEADS.items():
        params = [p for part in parts(model) for p in part.parameters()]
        if name == off:
            assert all(not p.requires_grad and p.grad is None for p in params), name
        else:
            assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in params), name
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.backbone.parameters())


def test_all_weights_zero_is_an_error():
    with pytest.raises(ValueError, match="all loss weights"):
        build_model(tiny(loss_reg=0.0, loss_cls=0.0, loss_vis=0.0))
    model = build_model(tiny())
    with pytest.raises(ValueError, match=">= 0"):
        model.set_loss_weights(LossWeights(reg=-1.0))


def test_padding_does_not_change_the_joints():
    torch.manual_seed(0)
    model = build_model(tiny()).eval()
    images = torch.rand(1, 3, SIZE[1], SIZE[0])
    short = torch.tensor([[4, 5, 6]])
    padded = torch.tensor([[4, 5, 6, 0, 0]])
    other = torch.tensor([[4, 5, 7]])
    with torch.no_grad():
        a = model(images, short)[1]
        b = model(images, padded)[1]
        c = model(images, other)[1]
    assert torch.allclose(a, b, atol=1e-6)
    assert not torch.allclose(a, c, atol=1e-7)  # the sentence matters
    with pytest.raises(ValueError, match="max_tokens"):
        model(images, torch.arange(1, 11)[None])


def test_pooled_fusion_is_smaller_and_trains():
    torch.manual_seed(0)
    paper, pooled = build_model(tiny()), build_model(tiny(fusion="pooled", pooled_size=(3, 4)))
    assert pooled.visuomotor.in_features < paper.visuomotor.in_features
    assert pooled.visuomotor.in_features == (4 * 3 * 4 + 2 * 2) * 9 * 4 + 8 * 4  # P7 (2x2) is kept
    losses, pred = pooled.train()(*batch())
    losses["total"].backward()
    assert pred.shape == (2, 6) and pooled.visuomotor.mlp[0].weight.grad is not None


def test_config_round_trip_and_errors():
    cfg = tiny(fusion="pooled")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown keys"):
        ModelConfig.from_dict({**cfg.to_dict(), "lerning_rate": 1})
    with pytest.raises(ValueError, match="backbone"):
        tiny(backbone="vgg16")
    with pytest.raises(ValueError, match="size_divisible"):
        tiny(size_divisible=20)
    train = merged(
        PARAMS["train"],
        {
            "backbone": "resnet50",
            "input_size": [990, 540],
            "loss": {"reg": 0},
            "pyramid_levels": 5,
            "frame": "image",
            "crop_outline": False,
            "anchors": {"sizes": [30, 53, 90, 100, 150], "scale_with_input": False},
            "language": {"padding": "fixed"},  # the pooled head reads every token position
            "visuomotor": {
                "fusion": "pooled",
                "reach": "regress",
                "level_features": False,
                "block_levels": False,
                "sentence_levels": False,
                "sentence_levels_alone": False,
            },
        },
    )
    c = config_from_params(train, vocab_size=40, image_size=(990, 540), board=PARAMS["backgrounds"]["board"])
    got = (c.backbone, c.input_size, c.loss.reg, c.vocab_size, c.visuomotor.fusion)
    assert got == ("resnet50", (990, 540), 0.0, 40, "pooled")
    assert c.class_names == CLASS_NAMES
    # The paper's 990 x 540 pyramid: padded to 992 x 544.
    assert c.level_shapes() == [(68, 124), (34, 62), (17, 31), (9, 16), (5, 8)]


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    tok = Tokenizer.build(["pick up the red cube", "the blue pyramid"])
    cfg = tiny(vocab_size=len(tok))
    model = build_model(cfg).eval()
    save_model(tmp_path / "model.pt", model, cfg, tok, step=7)
    loaded = load(tmp_path)  # a folder holding model.pt
    assert loaded.tokenizer == tok and loaded.class_names == CLASS_NAMES and loaded.step == 7
    assert loaded.config == cfg and not loaded.training
    tokens, mask = encode(loaded.tokenizer, ["the red cube", "pick up the blue pyramid now"])
    assert tokens[1, -1] == 1  # "now" is unknown
    images = torch.rand(2, 3, SIZE[1], SIZE[0])
    with torch.no_grad():
        assert torch.equal(model(images, tokens, mask)[1], loaded(images, tokens, mask)[1])
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="bad.pt"):
        load(tmp_path / "bad.pt")


def test_pretrained_backbone_weights(tmp_path):
    torch.manual_seed(1)
    ref = torchvision.models.resnet18(weights=None)
    torch.save(ref.state_dict(), tmp_path / "r18.pth")
    bb = build_backbone("resnet18", pretrained=tmp_path / "r18.pth")
    assert torch.equal(bb.body.conv1.weight, ref.conv1.weight)
    assert isinstance(bb.body.bn1, torchvision.ops.FrozenBatchNorm2d)  # auto: frozen with weights
    assert isinstance(build_backbone("resnet18").body.bn1, torch.nn.BatchNorm2d)  # trainable without
    torch.save(torchvision.models.resnet34(weights=None).state_dict(), tmp_path / "r34.pth")
    with pytest.raises(InputError, match="r34.pth"):
        build_backbone("resnet18", pretrained=tmp_path / "r34.pth")


# ----------------------------------------------------------------------------- the CPU recipe's parts


def _camera(n: int) -> torch.Tensor:
    """A camera 0.5 m above and in front of the board (fx, fy, cx, cy, R, t) for SIZE images."""
    from model.data import camera_vector
    from model.predict import scaled_camera
    from tests.fixtures.cameras import look_at_calibration

    cam = camera_vector(scaled_camera(look_at_calibration(BOARD), (990, 540)))
    return torch.from_numpy(cam)[None].repeat(n, 1)


def test_group_norm_everywhere_and_scaled_anchors():
    train = merged(
        PARAMS["train"],
        {
            "backbone": "resnet18",
            "input_size": [496, 272],
            "norm": "group",
            "fpn_channels": 64,
            "pyramid_levels": 5,
            "frame": "image",
            "crop_outline": False,
            "anchors": {"sizes": [30, 53, 90, 100, 150], "scale_with_input": True},
        },
    )
    cfg = config_from_params(train, vocab_size=12, image_size=(990, 540), board=PARAMS["backgrounds"]["board"])
    assert cfg.anchors.sizes == pytest.approx(
        [30 * 496 / 990, 53 * 496 / 990, 90 * 496 / 990, 100 * 496 / 990, 150 * 496 / 990], abs=1e-3
    )
    model = build_model(cfg)
    kinds = {type(m).__name__ for m in model.modules()}
    assert "GroupNorm" in kinds and "BatchNorm2d" not in kinds and "FrozenBatchNorm2d" not in kinds
    with pytest.raises(ValueError, match="group"):
        build_backbone("mobilenet_v2", norm="group")


def test_the_patch_stem_keeps_the_pyramid_and_takes_fewer_multiply_adds():
    """stem 'patch': one 4 x 4 stride-4 convolution, no max-pool; P3-P5 as the resnet stem gives them."""
    x = torch.rand(2, 3, 192, 320)
    resnet_stem = build_backbone("resnet10", "group", 5, None, 64, 3)
    patch = build_backbone("resnet10", "group", 5, None, 64, 3, stem="patch")
    conv = patch.body.conv1
    assert (conv.kernel_size, conv.stride, conv.in_channels, conv.out_channels) == ((4, 4), (4, 4), 3, 64)
    assert isinstance(patch.body.maxpool, torch.nn.Identity)
    assert not isinstance(resnet_stem.body.maxpool, torch.nn.Identity)
    with torch.no_grad():
        shapes = {k: v.shape for k, v in patch(x).items()}
        assert shapes == {k: v.shape for k, v in resnet_stem(x).items()}
        # C1 at stride 4 either way, from 48 instead of 147 inputs per output and at 1/4 of the positions
        assert patch.body.maxpool(patch.body.conv1(x)).shape == (2, 64, 48, 80)
    assert conv.weight.numel() < resnet_stem.body.conv1.weight.numel() / 3
    with pytest.raises(ValueError, match="stem 'patch' is available for ResNet backbones"):
        build_backbone("mobilenet_v2", stem="patch")
    with pytest.raises(ValueError, match="no pretrained weights"):
        build_backbone("resnet18", pretrained="weights.pth", stem="patch")
    with pytest.raises(ConfigError, match="stem: 'patch': the stem is a ResNet's"):
        ModelConfig(backbone="mobilenet_v2", stem="patch")
    # a model config with the resnet stem writes no stem key: checkpoints before it keep their bytes
    assert "stem" not in ModelConfig().to_dict() and ModelConfig(stem="patch").to_dict()["stem"] == "patch"


def _conv_multiply_adds(net: torch.nn.Module, x: torch.Tensor) -> tuple[int, dict]:
    """Multiply-adds of every convolution of one forward of `net` on `x`, and its output."""
    total = 0

    def count(module, _inputs, output):
        nonlocal total
        k = module.weight[0].numel()  # in_channels / groups x kernel
        total += output.numel() * k

    hooks = [m.register_forward_hook(count) for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    with torch.no_grad():
        out = net(x)
    for h in hooks:
        h.remove()
    return total, out


def test_a_narrower_resnet_keeps_the_pyramid_and_quarters_the_backbone_at_half_width():
    """width 32: torchvision's blocks at 32 / 64 / 128 / 256 channels, the FPN's P3-P5 unchanged in
    shape, about a quarter of the backbone's multiply-adds; 64 is torchvision's own ResNet."""
    x = torch.rand(2, 3, 192, 320)
    torch.manual_seed(0)
    wide = build_backbone("resnet10", "group", 5, None, 64, 3)
    torch.manual_seed(0)
    same = build_backbone("resnet10", "group", 5, None, 64, 3, width=64)
    assert all(torch.equal(a, b) for a, b in zip(wide.state_dict().values(), same.state_dict().values()))
    narrow = build_backbone("resnet10", "group", 5, None, 64, 3, width=32)
    body = narrow.body
    assert [body.conv1.out_channels] + [getattr(body, f"layer{i}")[0].conv2.out_channels for i in (1, 2, 3, 4)] == [
        32,
        32,
        64,
        128,
        256,
    ]
    assert body.bn1.num_groups == 16  # 2 channels a group, as at width 64: no instance norm
    assert body.layer2[0].downsample[1].num_groups == 32
    wide_macs, wide_out = _conv_multiply_adds(wide.body, x)
    narrow_macs, narrow_out = _conv_multiply_adds(body, x)
    # (1/2)**2 of every convolution's but the first's, which has 3 colours in and so costs 1/2
    assert 0.26 < narrow_macs / wide_macs < 0.30
    assert {k: v.shape[1:] for k, v in narrow_out.items()} == {
        k: (v.shape[1] // 2, *v.shape[2:]) for k, v in wide_out.items()
    }
    with torch.no_grad():
        assert {k: v.shape for k, v in narrow(x).items()} == {k: v.shape for k, v in wide(x).items()}
    # initialised as torchvision's constructor initialises: unit norms, He-normal convolutions
    assert torch.equal(body.layer3[0].bn2.weight, torch.ones(128)) and not body.layer3[0].bn2.bias.any()
    fan_out = body.layer4[0].conv1.weight[0].numel() / body.layer4[0].conv1.in_channels * 256
    assert body.layer4[0].conv1.weight.std().item() == pytest.approx((2 / fan_out) ** 0.5, rel=0.05)
    bottleneck = build_backbone("resnet50", "group", 5, None, 64, 3, width=16)
    assert bottleneck.body.layer2[-1].conv3.out_channels == 4 * 32  # C3 for the FPN: 2 x width x expansion
    with pytest.raises(ValueError, match="width 32 is available for ResNet backbones"):
        build_backbone("mobilenet_v2", width=32)
    with pytest.raises(ValueError, match="width 32 has no pretrained weights"):
        build_backbone("resnet18", pretrained="weights.pth", width=32)
    with pytest.raises(ConfigError, match="width: 32: the width is a ResNet's"):
        ModelConfig(backbone="mobilenet_v2", width=32)
    # a model config at torchvision's width writes no width key: checkpoints before it keep their bytes
    assert "width" not in ModelConfig().to_dict() and ModelConfig(width=32).to_dict()["width"] == 32


def test_smooth_l1_beta_is_the_configured_one():
    torch.manual_seed(0)
    images, tokens, mask, targets, joints = batch()
    losses = {}
    for beta in (1.0 / 9.0, 1.0):
        torch.manual_seed(0)
        model = build_model(tiny(smooth_l1_beta=beta, loss_cls=0.0, loss_vis=0.0)).train()
        losses[beta] = float(model(images, tokens, mask, targets, joints)[0]["reg"])
    assert losses[1.0 / 9.0] > losses[1.0]  # a smaller beta: the L1 part starts earlier (larger loss)


def test_grounded_head_trains_and_follows_the_camera():
    torch.manual_seed(0)
    cfg = tiny(
        fusion="grounded", camera=True, norm="group", fpn_channels=32, loss_ground=1.0, replay=16, replay_batch=4
    )
    model = build_model(cfg).train()
    images, tokens, mask, targets, joints = batch()
    target_boxes = torch.tensor([[10.0, 20.0, 60.0, 70.0], [100.0, 30.0, 140.0, 90.0]])
    losses, pred = model(images, tokens, mask, targets, joints, camera=_camera(2), target_boxes=target_boxes)
    assert set(losses) == {"reg", "cls", "vis", "ground", "replay", "total"}
    assert torch.allclose(losses["total"], sum(losses[k] for k in ("reg", "cls", "vis", "ground", "replay")))
    losses["total"].backward()
    assert model.visuomotor.tower.query.weight.grad is not None
    with pytest.raises(ValueError, match="target_boxes"):
        model(images, tokens, mask, targets, joints, camera=_camera(2))
    model.eval()
    with torch.no_grad():
        _, a = model(list(images), tokens, mask, camera=_camera(2))
        moved = _camera(2)
        moved[:, 13] += 0.05  # the board 5 cm to the side: the same pixels are other cells
        _, b = model(list(images), tokens, mask, camera=moved)
        _, c, alt = model(list(images), tokens, mask, camera=_camera(2), alt_tokens=tokens, alt_mask=mask)
    assert torch.equal(a, c) and torch.equal(a, alt)
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="camera"):
        with torch.no_grad():
            model(list(images), tokens, mask)


def test_loss_ground_is_unused_without_the_grounded_head():
    model = build_model(tiny(fusion="pooled", pooled_size=(3, 4), loss_ground=1.0))
    assert model.loss_weights.ground == 0.0


def test_the_class_prior_trains_the_named_class_and_is_off_without_the_class_loss():
    torch.manual_seed(0)
    cfg = tiny(fusion="grounded", camera=True, fpn_channels=32, loss_ground=1.0, class_prior=True, decode="mode")
    model = build_model(cfg).train()
    images, tokens, mask, targets, joints = batch()
    target_boxes = torch.tensor([[10.0, 20.0, 60.0, 70.0], [100.0, 30.0, 140.0, 90.0]])
    kw = {"camera": _camera(2), "target_boxes": target_boxes}
    losses, _ = model(images, tokens, mask, targets, joints, target_labels=torch.tensor([1, 9]), **kw)
    assert "named" in losses
    assert torch.allclose(losses["total"], sum(losses[k] for k in ("reg", "cls", "vis", "ground", "named")))
    losses["total"].backward()
    assert model.visuomotor.named_class.weight.grad is not None
    with pytest.raises(ValueError, match="target_labels"):
        model(images, tokens, mask, targets, joints, **kw)
    model.eval()
    with torch.no_grad():
        _, a, alt = model(list(images), tokens, mask, camera=_camera(2), alt_tokens=tokens, alt_mask=mask)
    assert torch.equal(a, alt)
    # the loss ablation without classes: nothing to read, so no prior (and no error)
    ablated = build_model(tiny(fusion="grounded", camera=True, fpn_channels=32, class_prior=True, loss_cls=0.0))
    assert ablated.visuomotor.named_class is None


def test_block_levels_add_the_level_loss_of_every_matched_block():
    """With block_levels the training losses hold `level` (weighted as the joints), from the
    targets' block levels; without them in the targets it is an error naming them."""
    torch.manual_seed(0)
    cfg = tiny(
        fusion="grounded",
        camera=True,
        norm="group",
        fpn_channels=32,
        loss_ground=1.0,
        reach="cell",
        level_features=True,
        block_levels=True,
    )
    model = build_model(cfg).train()
    model.visuomotor.set_cell_joints(torch.rand(cfg.num_cells, 6))
    images, tokens, mask, targets, joints = batch()
    with_levels = [{**t, "levels": torch.arange(len(t["labels"]))} for t in targets]
    target_boxes = torch.tensor([[10.0, 20.0, 60.0, 70.0], [100.0, 30.0, 140.0, 90.0]])
    kw = {"camera": _camera(2), "target_boxes": target_boxes, "target_cells": torch.tensor([3, 70])}
    losses, _ = model(images, tokens, mask, with_levels, joints, **kw)
    assert float(losses["level"]) > 0
    parts = ("reg", "cls", "vis", "cell", "level", "ground")
    assert torch.allclose(losses["total"], sum(losses[k] for k in parts))
    losses["total"].backward()
    assert model.visuomotor.level[-1].weight.grad.abs().sum() > 0  # zero at the start: its last layer learns first
    with pytest.raises(ValueError, match="levels"):
        model(images, tokens, mask, targets, joints, **kw)


def test_sentence_levels_alone_add_the_cross_entropy_of_the_sentences_level_logits():
    """With sentence_levels_alone the training losses hold `sentence_level` (weighted as the joints):
    the sentence's per-level logits alone against the target cell's level (cell mod levels); the
    sentence's layer learns from it even where the cells' loss gives it nothing."""
    torch.manual_seed(0)
    common = {"fusion": "grounded", "camera": True, "norm": "group", "fpn_channels": 32, "loss_ground": 1.0}
    cfg = tiny(**common, reach="cell", sentence_levels=True, sentence_levels_alone=True)
    model = build_model(cfg).train()
    model.visuomotor.set_cell_joints(torch.rand(cfg.num_cells, 6))
    images, tokens, mask, targets, joints = batch()
    target_boxes = torch.tensor([[10.0, 20.0, 60.0, 70.0], [100.0, 30.0, 140.0, 90.0]])
    cells = torch.tensor([3, 70])  # levels 3 and 6
    kw = {"camera": _camera(2), "target_boxes": target_boxes, "target_cells": cells}
    losses, _ = model(images, tokens, mask, targets, joints, **kw)
    # zero at the start: every level alike
    torch.testing.assert_close(losses["sentence_level"], torch.log(torch.tensor(8.0)))
    parts = ("reg", "cls", "vis", "cell", "sentence_level", "ground")
    assert torch.allclose(losses["total"], sum(losses[k] for k in parts))
    head = model.visuomotor
    said = head.sentence_level_logits(*model.language(tokens, mask))
    torch.testing.assert_close(head.sentence_level_loss(said, cells), F.cross_entropy(said, torch.tensor([3, 6])))
    losses["sentence_level"].backward()
    assert head.sentence_level.weight.grad is not None and head.sentence_level.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="target_cells"):
        model(images, tokens, mask, targets, joints, camera=_camera(2), target_boxes=target_boxes)
    plain = build_model(tiny(**common, reach="cell", sentence_levels=True)).train()
    plain.visuomotor.set_cell_joints(torch.rand(cfg.num_cells, 6))
    assert "sentence_level" not in plain(images, tokens, mask, targets, joints, **kw)[0]
    with pytest.raises(ValueError, match="sentence_levels"):
        build_model(tiny(**common, reach="cell", sentence_levels_alone=True))
