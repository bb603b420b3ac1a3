"""The stem's channels-last max-pool gives nn.MaxPool2d's outputs and gradients."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from model.detector import build_backbone
from model.pooling import StemMaxPool2d


@pytest.mark.parametrize("shape", [(2, 8, 31, 40), (1, 3, 16, 16)])
@pytest.mark.parametrize("geometry", [(3, 2, 1), (2, 2, 0), (3, 1, 1)])
def test_same_outputs_and_gradients(shape: tuple[int, ...], geometry: tuple[int, int, int]) -> None:
    g = torch.Generator().manual_seed(0)
    # after a ReLU, as in the stem: many ties (zeros), where the gradient goes to the first maximum
    x = torch.relu(torch.randn(shape, generator=g)).round(decimals=1).requires_grad_(True)
    ref, fast = nn.MaxPool2d(*geometry), StemMaxPool2d(*geometry)
    want = ref(x)
    grad = torch.randn(want.shape, generator=g)
    (want_dx,) = torch.autograd.grad(want, x, grad)
    got = fast(x)
    (got_dx,) = torch.autograd.grad(got, x, grad)
    assert got.is_contiguous()
    assert torch.equal(got, want)
    assert torch.equal(got_dx, want_dx)
    with torch.no_grad():
        assert torch.equal(fast(x), want)


def test_other_inputs_take_the_plain_pool() -> None:
    x = torch.rand(1, 4, 9, 9).contiguous(memory_format=torch.channels_last)
    assert torch.equal(StemMaxPool2d(3, 2, 1)(x), nn.MaxPool2d(3, 2, 1)(x))
    y, i = StemMaxPool2d(3, 2, 1, return_indices=True)(x)
    assert torch.equal(i, nn.MaxPool2d(3, 2, 1, return_indices=True)(x)[1])


def test_resnet_stems_use_it() -> None:
    assert isinstance(build_backbone("resnet10", "group", width=32).body.maxpool, StemMaxPool2d)
    assert isinstance(build_backbone("resnet10", "group", stem="patch").body.maxpool, nn.Identity)
