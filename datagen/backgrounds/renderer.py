"""A physical camera's photo of a scene: pinhole render, lens distortion, then blur, vignetting
and sensor noise."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, cast

import cv2
import numpy as np

from core.camera import CV_TO_GL
from datagen.backgrounds.cameras import CameraModel
from datagen.backgrounds.gl import pyrender


@dataclass(frozen=True)
class Sensor:
    """The camera's flaws applied after the optics."""

    blur_px: float  # Gaussian sigma of the lens/AA-filter softness, pixels
    shot_noise: float  # variance per unit intensity (photon noise)
    read_noise: float  # std of signal-independent noise
    vignetting: float  # relative fall-off at the image corners

    @classmethod
    def from_params(cls, cfg: Mapping[str, Any]) -> Sensor:
        """From `backgrounds.sensor` (every key required)."""
        return cls(**{k: float(cfg[k]) for k in cls.__dataclass_fields__})


class PhotoRenderer:
    """Renders scenes through one physical camera: `render()` returns a uint8 RGB photo."""

    def __init__(self, cam: CameraModel, supersample: int = 1):
        self.cam, self.ss = cam, int(supersample)
        w, h = cam.size
        s = self.ss
        # Hi-res distorted pixel grid: hi-res pixel i covers original coordinate (i + 0.5)/s - 0.5.
        u, v = np.meshgrid((np.arange(w * s) + 0.5) / s - 0.5, (np.arange(h * s) + 0.5) / s - 0.5)
        pts = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        xy = cv2.undistortPoints(pts, cam.K, cam.dist, R=np.eye(3), P=np.eye(3), criteria=crit).reshape(-1, 2)
        fx, fy = cam.K[0, 0] * s, cam.K[1, 1] * s
        pad = 4
        xr, yr = fx * xy[:, 0], fy * xy[:, 1]
        cxr, cyr = pad - xr.min(), pad - yr.min()
        self.render_size = (int(np.ceil(xr.max() + cxr)) + pad, int(np.ceil(yr.max() + cyr)) + pad)
        self.K_render = np.array([[fx, 0, cxr], [0, fy, cyr], [0, 0, 1.0]])
        self.map_x = (xr + cxr).reshape(h * s, w * s).astype(np.float32)
        self.map_y = (yr + cyr).reshape(h * s, w * s).astype(np.float32)
        self.renderer = pyrender.OffscreenRenderer(*self.render_size)
        self.flags = pyrender.RenderFlags.SHADOWS_SPOT

    def pinhole(self, scene: pyrender.Scene, T_cw: np.ndarray, shadows: bool = True) -> np.ndarray:
        """The ideal pinhole render (K_render, no distortion), float32 RGB in [0, 1]."""
        K = self.K_render
        # pyrender's principal point is in continuous window coordinates (pixel centres at
        # +0.5); OpenCV's is in pixel-index coordinates, hence the half-pixel shift.
        camera = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, znear=0.02, zfar=12.0)
        node = scene.add(camera, pose=T_cw @ CV_TO_GL)
        # A fresh GL context per photo: state left by the previous scene (shadow maps) changed a
        # few pixels, and a photo must not depend on which photos were rendered before it.
        self.renderer.delete()
        self.renderer = pyrender.OffscreenRenderer(*self.render_size)
        try:
            color, _ = self.renderer.render(scene, flags=self.flags if shadows else pyrender.RenderFlags.NONE)
        finally:
            scene.remove_node(node)
        return color.astype(np.float32) / 255.0

    def distort(self, pinhole: np.ndarray) -> np.ndarray:
        """Warp a pinhole render into the distorted camera image (float32, camera size)."""
        hi = cv2.remap(pinhole, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if self.ss == 1:
            return hi
        return cv2.resize(hi, self.cam.size, interpolation=cv2.INTER_AREA)

    def render(
        self,
        scene: pyrender.Scene,
        T_cw: np.ndarray,
        rng: np.random.Generator,
        sensor: Sensor,
        meter_world: np.ndarray | None = None,
        shadows: bool = True,
    ) -> np.ndarray:
        """Photo (uint8 RGB): pinhole render, auto-exposure metered on `meter_world` points
        (the paper sheet), white balance error, distortion, blur, vignetting, noise."""
        img = self.pinhole(scene, T_cw, shadows)
        gain = 1.0
        if meter_world is not None:
            level = self._meter(img, T_cw, meter_world)
            gain = np.clip(rng.uniform(0.72, 0.88) / max(level, 1e-3), 0.5, 4.0)
        wb = rng.uniform(0.95, 1.05, 3).astype(np.float32)
        img = self.distort(img) * np.float32(gain) * wb
        if sensor.blur_px > 0:
            img = cast(np.ndarray, cv2.GaussianBlur(img, (0, 0), sensor.blur_px))  # cv2 stubs: Mat | int/float array
        w, h = self.cam.size
        u, v = np.meshgrid(np.linspace(-1, 1, w, dtype=np.float32), np.linspace(-1, 1, h, dtype=np.float32))
        img *= (1 - sensor.vignetting * (u * u + v * v) / 2)[..., None]
        img = np.clip(img, 0, 1)
        sigma = np.sqrt(sensor.shot_noise * img + sensor.read_noise**2)
        noise = (
            rng.standard_normal(img.shape, dtype=np.float32) * 0.7
            + rng.standard_normal(img.shape[:2], dtype=np.float32)[..., None] * 0.7
        )
        img = img + sigma * noise
        return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)

    def _meter(self, img: np.ndarray, T_cw: np.ndarray, points_world: np.ndarray) -> float:
        """Brightness of the paper white: 80th percentile of luminance inside the polygon."""
        T_wc = np.linalg.inv(T_cw)
        pc = points_world @ T_wc[:3, :3].T + T_wc[:3, 3]
        px = (pc[:, :2] / pc[:, 2:]) * np.diag(self.K_render)[:2] + self.K_render[:2, 2]
        mask = np.zeros(img.shape[:2], np.uint8)
        cv2.fillConvexPoly(mask, cv2.convexHull(px.astype(np.float32)).astype(np.int32), 1)
        lum = img.mean(axis=2)[mask > 0]
        return float(np.percentile(lum, 80)) if lum.size else 0.5

    def close(self) -> None:
        self.renderer.delete()
