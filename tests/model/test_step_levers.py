"""The step levers of issue 19: the language encoder padded to each batch's longest sentence
(`train.language.padding: longest`) and one conv tower for both detection heads
(`train.head_tower: shared`), thirty-first session; the batch's focal loss at once
(`train.focal_loss: batched`) and the grounding tower in the training precision
(`train.precision_scope: grounding`), thirty-second."""

from __future__ import annotations

import pytest
import torch
from torchvision.models.detection.retinanet import RetinaNetClassificationHead, RetinaNetHead
from torchvision.ops import sigmoid_focal_loss

from model.config import ConfigError, ModelConfig
from model.detector import BatchedFocalClassificationHead, SharedTowerHead, sigmoid_focal_loss_by_log
from model.language import LanguageEncoder
from model.network import build_model
from tests.fixtures.project import tiny_config
from tests.model.test_model import SIZE, _camera, batch

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def tiny(**kw) -> ModelConfig:
    return tiny_config(**{"input_size": SIZE, "vocab_size": 12, "max_tokens": 8, **kw})


def test_longest_padding_gives_the_fixed_encodings_of_the_real_tokens() -> None:
    torch.manual_seed(0)
    fixed = LanguageEncoder(12, 8, d_model=16, heads=2, layers=2, ff_dim=32, dropout=0.0).eval()
    longest = LanguageEncoder(12, 8, d_model=16, heads=2, layers=2, ff_dim=32, dropout=0.0, padding="longest").eval()
    longest.load_state_dict(fixed.state_dict())
    tokens = torch.tensor([[2, 3, 4, 0, 0, 0], [5, 6, 7, 8, 9, 0]])
    with torch.no_grad():
        a, mask_a = fixed(tokens, tokens != 0)
        b, mask_b = longest(tokens, tokens != 0)
    assert a.shape == (2, 8, 16) and b.shape == (2, 5, 16)  # max_tokens; the longest sentence's 5 tokens
    assert torch.equal(mask_a[:, :5], mask_b) and not mask_a[:, 5:].any()
    torch.testing.assert_close(b, a[:, :5], atol=1e-6, rtol=0)
    assert not a[:, 5:].any()
    with pytest.raises(ValueError, match="max_tokens"):
        longest(torch.arange(1, 11)[None], torch.ones(1, 10, dtype=torch.bool))
    with pytest.raises(ValueError, match="padding"):
        LanguageEncoder(12, 8, padding="shortest")


def test_longest_padding_is_the_grounded_fusions_only() -> None:
    assert tiny(fusion="grounded", padding="longest").language.padding == "longest"
    for fusion in ("paper", "pooled"):
        with pytest.raises(ConfigError, match="language.padding"):
            tiny(fusion=fusion, padding="longest")


def test_longest_padding_gives_the_grounded_heads_joints() -> None:
    kw = dict(fusion="grounded", camera=True, norm="group", fpn_channels=32)
    torch.manual_seed(0)
    fixed = build_model(tiny(**kw)).eval()
    longest = build_model(tiny(**kw, padding="longest")).eval()
    longest.load_state_dict(fixed.state_dict())
    images, tokens, mask, _, _ = batch()
    with torch.no_grad():
        _, a = fixed(list(images), tokens, mask, camera=_camera(2))
        _, b = longest(list(images), tokens, mask, camera=_camera(2))
    torch.testing.assert_close(b, a, atol=1e-5, rtol=0)


def test_the_shared_tower_is_computed_once_for_both_heads() -> None:
    torch.manual_seed(0)
    separate = build_model(tiny(norm="group", fpn_channels=32, head_depth=2))
    torch.manual_seed(0)
    shared = build_model(tiny(norm="group", fpn_channels=32, head_depth=2, head_tower="shared"))
    assert type(separate.head) is RetinaNetHead and isinstance(shared.head, SharedTowerHead)
    head = shared.head
    assert isinstance(head.classification_head.conv, torch.nn.Identity)
    assert isinstance(head.regression_head.conv, torch.nn.Identity)
    # the tower is the classification head's (its layers and initialisation); the box head's is gone
    for a, b in zip(head.tower.parameters(), separate.head.classification_head.conv.parameters()):
        assert torch.equal(a, b)
    tower_size = sum(p.numel() for p in separate.head.regression_head.conv.parameters())
    assert sum(p.numel() for p in separate.parameters()) - sum(p.numel() for p in shared.parameters()) == tower_size
    calls = []
    head.tower.register_forward_hook(lambda *_: calls.append(1))
    images, tokens, mask, targets, joints = batch()
    losses, _ = shared.train()(images, tokens, mask, targets, joints)
    assert len(calls) == 3 + 2 and losses["reg"] > 0 and losses["cls"] > 0  # once per level, P3-P7
    losses["total"].backward()
    assert all(p.grad is not None for p in head.tower.parameters())
    shared.eval()
    with torch.no_grad():
        dets, _ = shared(list(images))
    assert len(calls) == 2 * 5 and len(dets) == len(images)


@pytest.mark.parametrize("off", ["reg", "cls"])
def test_the_shared_tower_trains_while_either_detection_task_does(off: str) -> None:
    torch.manual_seed(0)
    model = build_model(tiny(head_tower="shared", **{f"loss_{off}": 0.0})).train()
    images, tokens, mask, targets, joints = batch()
    losses, _ = model(images, tokens, mask, targets, joints)
    losses["total"].backward()
    assert all(p.requires_grad and p.grad is not None for p in model.head.tower.parameters())
    sub = model.head.regression_head if off == "reg" else model.head.classification_head
    assert all(not p.requires_grad for p in sub.parameters())
    model = build_model(tiny(head_tower="shared", loss_reg=0.0, loss_cls=0.0))
    assert all(not p.requires_grad for p in model.head.tower.parameters())


def test_the_levers_leave_params_yamls_checkpoint_keys_as_they_were() -> None:
    flat = tiny().to_dict()
    # defaults: the bytes of earlier checkpoints
    assert "head_tower" not in flat and "padding" not in flat and "focal_loss" not in flat
    levers = tiny(fusion="grounded", head_tower="shared", padding="longest", focal_loss="batched")
    assert ModelConfig.from_dict(levers.to_dict()) == levers
    assert {"head_tower": "shared", "padding": "longest", "focal_loss": "batched"}.items() <= levers.to_dict().items()


def test_the_focal_loss_by_log_is_torchvisions() -> None:
    g = torch.Generator().manual_seed(0)
    x = (torch.randn(4000, 16, generator=g) * 8).requires_grad_()
    t = (torch.rand(4000, 16, generator=g) < 0.1).float()
    ours, theirs = sigmoid_focal_loss_by_log(x, t), sigmoid_focal_loss(x, t, reduction="none")
    # float32's rounding of each term (rtol), and its half ulp of 1 of log(1 + e) against log1p(e) (atol)
    torch.testing.assert_close(ours, theirs, rtol=1e-6, atol=6e-8)
    (g_ours,) = torch.autograd.grad(ours.sum(), x)
    (g_theirs,) = torch.autograd.grad(theirs.sum(), x)
    torch.testing.assert_close(g_ours, g_theirs, rtol=1e-5, atol=1e-7)


def test_the_batched_focal_loss_is_torchvisions_per_image_loss() -> None:
    torch.manual_seed(0)
    theirs = RetinaNetClassificationHead(8, 3, 5)
    ours = BatchedFocalClassificationHead(8, 3, 5)
    g = torch.Generator().manual_seed(1)
    logits = (torch.randn(3, 60, 5, generator=g) * 4).requires_grad_()
    matched = [torch.randint(-2, 2, (60,), generator=g) for _ in range(2)] + [torch.full((60,), -1)]
    matched[1][:20] = -2  # ignored anchors (between the matcher's thresholds)
    targets = [{"labels": torch.tensor([3, 1])}, {"labels": torch.tensor([0, 4])}, {"labels": torch.zeros(0).long()}]
    a = theirs.compute_loss(targets, {"cls_logits": logits}, matched)
    b = ours.compute_loss(targets, {"cls_logits": logits}, matched)
    torch.testing.assert_close(b, a, rtol=1e-6, atol=0)
    (ga,) = torch.autograd.grad(a, logits)
    (gb,) = torch.autograd.grad(b, logits)
    torch.testing.assert_close(gb, ga, rtol=1e-5, atol=1e-8)
    assert not gb[1, :20].any()  # ignored anchors learn nothing


def test_the_batched_focal_loss_keeps_torchvisions_initial_weights() -> None:
    torch.manual_seed(0)
    per_image = build_model(tiny(norm="group", head_depth=2))
    torch.manual_seed(0)
    batched = build_model(tiny(norm="group", head_depth=2, focal_loss="batched"))
    assert isinstance(batched.head.classification_head, BatchedFocalClassificationHead)
    assert type(per_image.head.classification_head) is RetinaNetClassificationHead
    a, b = per_image.state_dict(), batched.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # every later draw too
    images, tokens, mask, targets, joints = batch()
    torch.manual_seed(1)
    la, _ = per_image.train()(images, tokens, mask, targets, joints)
    torch.manual_seed(1)
    lb, _ = batched.train()(images, tokens, mask, targets, joints)
    torch.testing.assert_close(lb["cls"], la["cls"], rtol=1e-6, atol=0)


def _tower_dtypes(model) -> list[torch.dtype]:
    seen: list[torch.dtype] = []
    tower = model.visuomotor.tower
    tower.convs[0].register_forward_hook(lambda _m, _i, out: seen.append(out.dtype))
    return seen


def test_the_grounding_tower_takes_the_training_precision_in_training_only() -> None:
    kw = dict(fusion="grounded", camera=True, norm="group", fpn_channels=32, loss_ground=1.0)
    torch.manual_seed(0)
    model = build_model(tiny(**kw))
    seen = _tower_dtypes(model)
    images, tokens, mask, targets, joints = batch()
    boxes = torch.tensor([[10.0, 20.0, 60.0, 70.0], [100.0, 30.0, 140.0, 90.0]])
    step = dict(camera=_camera(2), target_boxes=boxes)
    model.set_training_precision(torch.bfloat16, "detector")
    model.train()(images, tokens, mask, targets, joints, **step)
    model.set_training_precision(torch.bfloat16, "grounding")
    losses, _ = model(images, tokens, mask, targets, joints, **step)
    levels = len(model.visuomotor.strides)  # the tower runs once per pyramid level
    assert seen == [torch.float32] * levels + [torch.bfloat16] * levels
    assert torch.isfinite(losses["total"]) and losses["ground"].dtype == torch.float32
    losses["total"].backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in model.visuomotor.tower.parameters())
    seen.clear()
    with torch.no_grad():
        model.eval()(list(images), tokens, mask, camera=_camera(2))
    assert seen == [torch.float32] * levels  # evaluation and prediction run in float32


def test_the_grounding_scope_leaves_a_head_without_a_tower_as_the_detector_scope() -> None:
    model = build_model(tiny(fusion="paper"))
    model.set_training_precision(torch.bfloat16, "grounding")  # the paper's head: no tower to autocast
    assert model.train_autocast == torch.bfloat16
    with pytest.raises(ValueError, match="precision scope"):
        model.set_training_precision(torch.bfloat16, "everything")


def test_the_settings_record_the_precision_scope_only_where_it_is_not_the_detectors() -> None:
    from model.training import TrainParams
    from pipeline.params.all_sections import load_all_params

    train = load_all_params()["train"]
    assert TrainParams.from_params({**train, "precision_scope": "grounding"}).record()["precision_scope"] == "grounding"
    assert "precision_scope" not in TrainParams.from_params({**train, "precision_scope": "detector"}).record()
