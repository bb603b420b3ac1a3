"""The board crop: the part of a calibrated image where blocks can be, at a fixed output size.

Blocks stand only on the board, so the model need not see the rest of the room. From an image's
camera (K at the image's size, R and t board -> OpenCV camera) the crop box is the bounding box of
the board's squared area, widened by `margin` on every side, from the board plane up to the top
of a full stack (`levels` blocks), grown about its centre to the output's aspect ratio:

    u_crop = (u - x0) * sx,   v_crop = (v - y0) * sy        (pixel-edge coordinates)

Boxes map by that affine map and back; the crop's intrinsics follow from it (pixel centres map
as cv2.resize maps them), so the crop is again a pinhole image with its own K, R and t. A crop box
reaching past the image is filled with grey (the photo's lens edge, never a block). With the
region's `outline`, so is every crop pixel outside the convex hull of the projected region (the
board + margin up to a full stack), where no block can be: an off-board distractor, the room.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np

from core.camera import project

FILL = 114  # grey for crop pixels outside the image (mid-level, as letterboxing detectors use)


@dataclass(frozen=True)
class BoardRegion:
    """The volume blocks can occupy: the squared area (+ margin) up to a full stack."""

    side: float  # metres: squares * square_size
    height: float  # metres: levels * block_size
    margin: float  # metres around the squared area (a noisy block sticks out of its cell)
    outline: bool = False  # crops show only the pixels inside the region's projected outline

    @classmethod
    def from_board(cls, board: Mapping[str, Any], margin: float, outline: bool = False) -> BoardRegion:
        """From params.yaml's `backgrounds.board` section."""
        return cls(
            side=float(board["squares"]) * float(board["square_size"]),
            height=float(board["levels"]) * float(board["block_size"]),
            margin=float(margin),
            outline=bool(outline),
        )

    @classmethod
    def of_train(cls, train: Mapping[str, Any], board: Mapping[str, Any]) -> BoardRegion | None:
        """The region params.yaml's `train` section frames (`crop_margin`, `crop_outline`), None
        where the model sees whole images (`frame: image`)."""
        if train["frame"] != "board":
            return None
        return cls.from_board(board, float(train["crop_margin"]), bool(train["crop_outline"]))

    def corners(self) -> np.ndarray:
        """(8, 3) board-frame corners of the region's box."""
        lo, hi = -self.margin, self.side + self.margin
        return np.array([[x, y, z] for x in (lo, hi) for y in (lo, hi) for z in (0.0, self.height)], float)


@dataclass(frozen=True)
class CropJitter:
    """How far a training crop's box may move (jittered_crop): scale by up to 1 +- `scale`, shift
    by up to `shift` of its size on each axis. Both 0: the board crop as it is."""

    scale: float
    shift: float

    def __bool__(self) -> bool:
        return bool(self.scale or self.shift)


@dataclass(frozen=True)
class Crop:
    """One image's crop: u_crop = (u - x0) * sx, v_crop = (v - y0) * sy (pixel edges)."""

    x0: float
    y0: float
    sx: float
    sy: float
    size: tuple[int, int]  # (width, height) of the crop
    # the region's outline (convex hull, crop pixel-centre coordinates): pixels outside it are FILL
    outline: tuple[tuple[float, float], ...] | None = None

    def as_vector(self) -> np.ndarray:
        return np.array([self.x0, self.y0, self.sx, self.sy], np.float32)

    def boxes_to_crop(self, boxes: Any) -> np.ndarray:
        """[N, 4] x1 y1 x2 y2 image pixels -> crop pixels."""
        b = np.asarray(boxes, np.float64).reshape(-1, 4)
        off = np.array([self.x0, self.y0, self.x0, self.y0])
        return (b - off) * np.array([self.sx, self.sy, self.sx, self.sy])

    def boxes_from_crop(self, boxes: Any) -> np.ndarray:
        """Inverse of boxes_to_crop."""
        b = np.asarray(boxes, np.float64).reshape(-1, 4)
        off = np.array([self.x0, self.y0, self.x0, self.y0])
        return b / np.array([self.sx, self.sy, self.sx, self.sy]) + off

    def points_to_crop(self, uv: Any) -> np.ndarray:
        """(..., 2) pixel-centre coordinates of the image -> of the crop."""
        p = np.asarray(uv, np.float64)
        return (p + 0.5 - np.array([self.x0, self.y0])) * np.array([self.sx, self.sy]) - 0.5

    def intrinsics(self, K: Any) -> np.ndarray:
        """K of the crop from K of the image (centres: u' = (u + 0.5 - x0) * sx - 0.5)."""
        K = np.asarray(K, float)
        K2 = K.copy()
        K2[0, :] *= self.sx
        K2[1, :] *= self.sy
        K2[0, 2] = (K[0, 2] + 0.5 - self.x0) * self.sx - 0.5
        K2[1, 2] = (K[1, 2] + 0.5 - self.y0) * self.sy - 0.5
        K2[2] = K[2]
        return K2

    def camera(self, cam: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """A camera {K, R, t} of the image -> that of the crop (R, t unchanged)."""
        return {"K": self.intrinsics(cam["K"]), "R": np.asarray(cam["R"], float), "t": np.asarray(cam["t"], float)}

    def inside(self) -> np.ndarray:
        """(H, W) bool of the crop: True inside the outline (with a pixel's slack), everywhere without one."""
        w, h = self.size
        if self.outline is None:
            return np.ones((h, w), bool)
        mask = np.zeros((h, w), np.uint8)
        points = np.round(np.asarray(self.outline) * 16).astype(np.int32)  # 4 fractional bits
        cv2.fillConvexPoly(mask, points, 1, lineType=cv2.LINE_8, shift=4)
        return cv2.dilate(mask, np.ones((3, 3), np.uint8)).astype(bool)

    def apply(self, image: np.ndarray) -> np.ndarray:
        """The crop of an (H, W, C) uint8 image at `size` (area resampling; outside the image and
        outside the outline: FILL)."""
        w, h = self.size
        cw, ch = w / self.sx, h / self.sy
        x0, y0 = int(round(self.x0)), int(round(self.y0))
        x1, y1 = int(round(self.x0 + cw)), int(round(self.y0 + ch))
        H, W = image.shape[:2]
        ya, yb, xa, xb = min(max(y0, 0), H), min(max(y1, 0), H), min(max(x0, 0), W), min(max(x1, 0), W)
        if ya >= yb or xa >= xb:  # wholly outside the image
            window = np.full((y1 - y0, x1 - x0, image.shape[2]), FILL, image.dtype)
        else:  # only the window gets a border, not the whole image (~1 ms less per sample)
            window = image[ya:yb, xa:xb]
            pad = (ya - y0, y1 - yb, xa - x0, x1 - xb)
            if any(pad):
                window = cv2.copyMakeBorder(window, *pad, cv2.BORDER_CONSTANT, value=(FILL,) * 3)
        out = cv2.resize(window, (w, h), interpolation=cv2.INTER_AREA)
        if self.outline is not None:
            out[~self.inside()] = FILL
        return out


def board_crop(cam: Mapping[str, Any], image_size: Sequence[int], region: BoardRegion, size: Sequence[int]) -> Crop:
    """The crop of an image of `image_size` (W, H) seen by camera {K, R, t}: integer crop box
    around the projected region, of the output's aspect ratio, output `size` (W, H); with
    `region.outline`, the region's projected outline in it."""
    centres = region_centres(cam, region)
    uv = centres + 0.5  # pixel edges
    (ux0, uy0), (ux1, uy1) = uv.min(0), uv.max(0)
    w, h = int(size[0]), int(size[1])
    aspect = w / h
    bw, bh = ux1 - ux0, uy1 - uy0
    if bw / bh < aspect:
        bw = bh * aspect
    else:
        bh = bw / aspect
    cw = int(math.ceil(bw))
    ch = max(1, int(round(cw / aspect)))
    if ch < bh:  # rounding must not cut the region
        ch = int(math.ceil(bh))
    x0 = int(math.floor((ux0 + ux1) / 2 - cw / 2))
    y0 = int(math.floor((uy0 + uy1) / 2 - ch / 2))
    # keep the box inside the image where it fits (fewer filled pixels, same region)
    W, H = int(image_size[0]), int(image_size[1])
    if cw <= W:
        x0 = min(max(x0, 0), W - cw) if ux0 >= 0 and ux1 <= W else x0
    if ch <= H:
        y0 = min(max(y0, 0), H - ch) if uy0 >= 0 and uy1 <= H else y0
    x0 = min(x0, int(math.floor(ux0)))  # the region stays inside, whatever the rounding
    y0 = min(y0, int(math.floor(uy0)))
    x0 = max(x0, int(math.ceil(ux1)) - cw)
    y0 = max(y0, int(math.ceil(uy1)) - ch)
    return _with_outline(Crop(float(x0), float(y0), w / cw, h / ch, (w, h)), centres, region)


def region_centres(cam: Mapping[str, Any], region: BoardRegion) -> np.ndarray:
    """(8, 2) pixel centres of the region's corners in the image of camera {K, R, t}."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(cam["R"], float)
    T[:3, 3] = np.asarray(cam["t"], float).ravel()
    return project(np.asarray(cam["K"], float), T, region.corners())


def _with_outline(crop: Crop, centres: np.ndarray, region: BoardRegion) -> Crop:
    """`crop` with the region's projected outline where `region.outline` asks for one."""
    if not region.outline:
        return crop
    hull = cv2.convexHull(crop.points_to_crop(centres).astype(np.float32)).reshape(-1, 2)
    return replace(crop, outline=tuple((float(u), float(v)) for u, v in hull))


def jittered_crop(
    crop: Crop,
    cam: Mapping[str, Any],
    region: BoardRegion,
    keep: Any,
    jitter: CropJitter,
    rng: np.random.Generator,
) -> Crop:
    """A training image's crop box, scaled by a factor drawn log-uniformly in [1 / (1 + scale),
    1 + scale] and shifted by up to `shift` of its size on each axis, at the same output size, so
    that the model sees new intrinsics (its camera follows from the crop, as a board crop's).
    `keep` [N, 4] (image pixels, x1 y1 x2 y2): boxes that stay wholly inside (the sample's blocks):
    the scale grows and the shift shrinks as far as they need. Integer crop boxes, as board_crop's."""
    w, h = crop.size
    aspect = w / h
    cw0, ch0 = w / crop.sx, h / crop.sy
    b = np.asarray(keep, np.float64).reshape(-1, 4)
    if len(b):
        (kx0, ky0), (kx1, ky1) = b[:, :2].min(0), b[:, 2:].max(0)
    else:
        kx0, ky0, kx1, ky1 = crop.x0 + cw0 / 2, crop.y0 + ch0 / 2, crop.x0 + cw0 / 2, crop.y0 + ch0 / 2
    scale = float(np.exp(rng.uniform(-1.0, 1.0) * np.log1p(jitter.scale)))
    shift = rng.uniform(-0.5, 0.5, size=2) * (2 * jitter.shift)
    need_w = math.ceil(kx1) - math.floor(kx0) + 2  # the kept boxes, a pixel of slack a side
    need_h = math.ceil(ky1) - math.floor(ky0) + 2
    cw = max(int(math.ceil(cw0 * scale)), need_w, int(math.ceil(need_h * aspect)))
    ch = max(int(round(cw / aspect)), need_h)
    x0 = crop.x0 + (cw0 - cw) / 2 + shift[0] * cw
    y0 = crop.y0 + (ch0 - ch) / 2 + shift[1] * ch
    x0 = int(math.floor(min(max(x0, math.ceil(kx1) + 1 - cw), math.floor(kx0) - 1)))
    y0 = int(math.floor(min(max(y0, math.ceil(ky1) + 1 - ch), math.floor(ky0) - 1)))
    return _with_outline(Crop(float(x0), float(y0), w / cw, h / ch, (w, h)), region_centres(cam, region), region)


__all__ = ["BoardRegion", "Crop", "CropJitter", "board_crop", "jittered_crop", "region_centres", "FILL"]
