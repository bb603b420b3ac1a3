"""The batched transform gives torchvision's transform's bits and RNG draws."""

from __future__ import annotations

import pytest
import torch
from torchvision.models.detection.transform import GeneralizedRCNNTransform

from model.transform import FixedSizeTransform

MEAN, STD = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]


def pair(size: tuple[int, int], divisible: int = 32) -> tuple[GeneralizedRCNNTransform, FixedSizeTransform]:
    w, h = size
    ref = GeneralizedRCNNTransform(h, max(w, h), MEAN, STD, size_divisible=divisible, fixed_size=(w, h))
    return ref, FixedSizeTransform(size, MEAN, STD, divisible)


def targets(n: int) -> list[dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(1)
    out = []
    for _ in range(n):
        xy = torch.rand(3, 2, generator=g) * 100
        boxes = torch.cat([xy, xy + 5 + torch.rand(3, 2, generator=g) * 20], 1)
        out.append({"boxes": boxes, "labels": torch.arange(3)})
    return out


@pytest.mark.parametrize("size", [(320, 192), (330, 180)])  # divisible by 32, and padded
@pytest.mark.parametrize("training", [True, False])
@pytest.mark.parametrize("as_tensor", [True, False])
def test_same_bits_and_draws_as_torchvision(size: tuple[int, int], training: bool, as_tensor: bool) -> None:
    ref, fast = pair(size)
    ref.train(training)
    fast.train(training)
    w, h = size
    images = torch.rand(3, 3, h, w, generator=torch.Generator().manual_seed(0))
    torch.manual_seed(5)
    want, want_t = ref(list(images), targets(3) if training else None)
    after_ref = torch.rand(4)
    torch.manual_seed(5)
    got, got_t = fast(images if as_tensor else list(images), targets(3) if training else None)
    after_fast = torch.rand(4)
    assert torch.equal(got.tensors, want.tensors)
    assert got.image_sizes == want.image_sizes
    assert torch.equal(after_fast, after_ref)  # the RNG stream goes on as after torchvision's
    if training:
        assert want_t is not None and got_t is not None
        for a, b in zip(got_t, want_t):
            assert a.keys() == b.keys()
            assert all(torch.equal(a[k], b[k]) for k in a)


def test_other_sizes_take_torchvision_path() -> None:
    ref, fast = pair((320, 192))
    ref.eval()
    fast.eval()
    images = [torch.rand(3, 150, 260), torch.rand(3, 192, 320)]
    want, _ = ref(images)
    got, _ = fast(images)
    assert torch.equal(got.tensors, want.tensors)
    assert got.image_sizes == want.image_sizes == [(192, 320), (192, 320)]


def test_targets_of_the_caller_unchanged() -> None:
    _, fast = pair((320, 192))
    fast.train()
    t = targets(2)
    _, out = fast(torch.rand(2, 3, 192, 320), t)
    assert out is not None
    out[0]["boxes"] = torch.zeros(1, 4)
    assert t[0]["boxes"].shape == (3, 4)
