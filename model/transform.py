"""torchvision's detection transform (normalise, resize, batch) with a batched path for the common
case: every image already at the model's fixed input size."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.transform import GeneralizedRCNNTransform


class FixedSizeTransform(GeneralizedRCNNTransform):
    """GeneralizedRCNNTransform with `fixed_size` (w, h), which also takes a batch tensor [N, 3, h, w].

    Images already at (h, w) are normalised as one batch and not resized. torchvision's bilinear
    resize to the same size is the identity and its box scaling a multiplication by 1, and this
    path makes the same draws from torch's RNG, so outputs and RNG stream are torchvision's to the
    bit (tests/model/test_transform.py). On the CPU profile's batch of 8 it takes 0.4 ms for 13 ms
    (`python -m bench.fast_paths`). Other inputs take torchvision's path unchanged."""

    def __init__(
        self, input_size: tuple[int, int], image_mean: list[float], image_std: list[float], size_divisible: int
    ) -> None:
        w, h = input_size
        super().__init__(h, max(w, h), image_mean, image_std, size_divisible=size_divisible, fixed_size=(w, h))

    def forward(
        self, images: Tensor | list[Tensor], targets: list[dict[str, Tensor]] | None = None
    ) -> tuple[ImageList, list[dict[str, Tensor]] | None]:
        assert self.fixed_size is not None  # set by __init__
        w, h = self.fixed_size
        at_size = all(img.dim() == 3 and tuple(img.shape[-2:]) == (h, w) and img.is_floating_point() for img in images)
        if not at_size or len(images) == 0:
            return super().forward(list(images), targets)
        if self.training and not self._skip_resize:
            # torchvision draws each training image's size from torch's RNG, also when there is one
            # size to draw from; the same draws keep the RNG stream (dropout, ...) as it was
            for _ in range(len(images)):
                self.torch_choice(self.min_size)
        batch = images if isinstance(images, Tensor) else torch.stack(images)
        mean = torch.as_tensor(self.image_mean, dtype=batch.dtype, device=batch.device)[:, None, None]
        std = torch.as_tensor(self.image_std, dtype=batch.dtype, device=batch.device)[:, None, None]
        batch = (batch - mean).div_(std)
        d = self.size_divisible
        pad_w, pad_h = -w % d, -h % d
        if pad_w or pad_h:  # torchvision's batch_images pads with zeros after normalising
            batch = F.pad(batch, (0, pad_w, 0, pad_h))
        # torchvision copies the target dicts (not the tensors) so that the caller's stay as they were
        copied = [dict(t) for t in targets] if targets is not None else None
        return ImageList(batch, [(h, w)] * len(batch)), copied
