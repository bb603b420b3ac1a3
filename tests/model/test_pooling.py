"""The stem's channels-last max-pool gives nn.MaxPool2d's outputs and gradients, and its pool-then-ReLU
torchvision's ReLU-then-pool's."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from model.detector import build_backbone
from model.pooling import StemMaxPool2d, StemPoolReLU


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


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("pool", [nn.MaxPool2d(3, 2, 1), StemMaxPool2d(3, 2, 1)])
def test_pool_then_relu_is_relu_then_pool_to_the_bit(dtype: torch.dtype, pool: nn.MaxPool2d) -> None:
    g = torch.Generator().manual_seed(1)
    # coarse values: ties among positive maxima and windows of negatives only (all-zero after a ReLU);
    # the gradient has signed zeros and ties too
    x = torch.randn(2, 8, 31, 40, generator=g).round(decimals=1).to(dtype)
    x[:, :, :6] = -x[:, :, :6].abs() - 0.1  # whole windows without a positive value
    grad = torch.randn(2, 8, 16, 20, generator=g).round(decimals=1).to(dtype)
    grad[0, 0, 0] = -0.0
    ref_x, got_x = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    want = nn.MaxPool2d(3, 2, 1)(nn.ReLU(inplace=False)(ref_x))
    got = StemPoolReLU(pool)(got_x)
    assert torch.equal(got, want) and got.dtype == dtype
    (want_dx,) = torch.autograd.grad(want, ref_x, grad)
    (got_dx,) = torch.autograd.grad(got, got_x, grad)
    bits = torch.int16 if dtype == torch.bfloat16 else torch.int32
    assert torch.equal(got_dx.view(bits), want_dx.view(bits))  # to the bit: signed zeros too
    assert (want_dx != 0).any() and (got_x.detach() <= 0).any()


def test_resnet_stems_use_it() -> None:
    body = build_backbone("resnet10", "group", width=32).body
    assert isinstance(body.maxpool, StemPoolReLU) and isinstance(body.maxpool.pool, StemMaxPool2d)
    assert isinstance(body.relu, nn.Identity)
    patch = build_backbone("resnet10", "group", stem="patch").body
    assert isinstance(patch.maxpool, nn.Identity) and isinstance(patch.relu, nn.ReLU)
