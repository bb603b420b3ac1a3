"""The ResNet stem's ReLU and max-pool, faster on the CPU with the same bits."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable
from torch.nn import functional as F


class _ChannelsLastMaxPool(torch.autograd.Function):
    """Forward in channels-last memory (vectorised over channels), backward PyTorch's NCHW one
    on the same indices: the same outputs and input gradients as F.max_pool2d, ties included."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, kernel: list[int], stride: list[int], padding: list[int]) -> Tensor:
        y, indices = torch.ops.aten.max_pool2d_with_indices(
            x.contiguous(memory_format=torch.channels_last), kernel, stride, padding, [1, 1], False
        )
        indices = indices.contiguous()  # flat h * w positions per channel, whatever the memory format
        ctx.save_for_backward(x, indices)
        ctx.geometry = (kernel, stride, padding)
        return y.contiguous()

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, None, None, None]:
        x, indices = ctx.saved_tensors
        kernel, stride, padding = ctx.geometry
        dx = torch.ops.aten.max_pool2d_with_indices_backward(
            grad.contiguous(), x, kernel, stride, padding, [1, 1], False, indices
        )
        return dx, None, None, None


class StemMaxPool2d(nn.MaxPool2d):
    """nn.MaxPool2d (no dilation, floor mode) that pools an NCHW CPU tensor in channels-last.

    PyTorch's NCHW CPU kernel is scalar: the 3 x 3 stride-2 pool of the CPU profile's stem took
    24.7 ms of a 537 ms step (reports/bench/step_profile_v10_avx2.json); in channels-last it takes
    1.5 ms, the two layout copies ~8 ms. Elsewhere (GPU, channels-last input, dilation, ceil mode,
    indices asked for) it is nn.MaxPool2d."""

    def forward(self, x: Tensor) -> Tensor:
        plain = self.dilation not in (1, (1, 1)) or self.ceil_mode or self.return_indices
        if plain or x.device.type != "cpu" or x.dim() != 4 or not x.is_contiguous():
            return super().forward(x)
        stride = self.stride if self.stride is not None else self.kernel_size
        return _ChannelsLastMaxPool.apply(x, _pair(self.kernel_size), _pair(stride), _pair(self.padding))


def _pair(v: Any) -> list[int]:
    return [v, v] if isinstance(v, int) else list(v)


class StemPoolReLU(nn.Module):
    """The stem's max-pool, then its ReLU: torchvision's ReLU-then-pool in the other order.

    max(relu(a), relu(b)) = relu(max(a, b)), so the outputs are the same, and so are the input
    gradients: where a window's maximum is positive both orders send its gradient to the same
    first maximum, and where it is not, both give every input of it a zero. The ReLU and its
    backward then run on the pooled quarter of the stem's activations (v10: [8, 32, 48, 80]
    instead of [8, 32, 96, 160])."""

    def __init__(self, pool: nn.MaxPool2d) -> None:
        super().__init__()
        self.pool = pool

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.pool(x), inplace=True)
