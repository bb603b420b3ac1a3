"""The two step levers of issue 19 (thirty-first session): the language encoder padded to each
batch's longest sentence (`train.language.padding: longest`) and one conv tower for both detection
heads (`train.head_tower: shared`)."""

from __future__ import annotations

import pytest
import torch
from torchvision.models.detection.retinanet import RetinaNetHead

from model.config import ConfigError, ModelConfig
from model.detector import SharedTowerHead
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
    assert "head_tower" not in flat and "padding" not in flat  # defaults: the bytes of earlier checkpoints
    both = tiny(fusion="grounded", head_tower="shared", padding="longest")
    assert ModelConfig.from_dict(both.to_dict()) == both
    assert {"head_tower": "shared", "padding": "longest"}.items() <= both.to_dict().items()
