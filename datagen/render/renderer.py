"""The block renderer: one off-screen pyrender scene per process that draws samples onto a photo,
and the rendered sample it returns."""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # before pyrender (and PyOpenGL) is first imported

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import pyrender

from core.camera import board_to_camera, opengl_camera_pose, project, scale_intrinsics
from core.noise import BlockNoise, block_noise
from datagen.render.compositing import adjust_photo, board_polygon, exposure_factor, shadow_polygons
from datagen.render.config import RenderConfig
from datagen.render.geometry import block_transforms, centroid_offset, local_vertices
from datagen.render.labels import hull_of, label_pixels, pixel_rays
from datagen.render.meshes import block_mesh, grain_atlas
from datagen.render.specs import Appearance, SampleSpec, draw_appearance

# Frames and conventions
# - Board frame: core/board.py. The calibration's rvec/tvec map board points into the OpenCV
#   camera (x right, y down, z forward); pyrender wants the OpenGL camera (x right, y up, z back)
#   as a pose in the world (= board) frame: `opengl_camera_pose`.
# - Pixels: OpenCV convention (pixel (u, v) has its centre at integer u, v). Rendering happens
#   directly at the output size (990 x 540) with K scaled per axis (`scale_intrinsics`), i.e. the
#   photo's non-uniform stretch; pyrender's IntrinsicsCamera puts the principal point at window
#   coordinate (cx, cy), where a pixel centre is at +0.5, hence the half-pixel shift.
# - Boxes: [x1, y1, x2, y2] in pixel-edge coordinates of the output image: x1 = leftmost visible
#   pixel column, x2 = rightmost + 1 (so 0 <= x1 < x2 <= width); a block with no visible pixel has
#   no box (None) and `present` False.
# - Block pose: datagen/render/geometry.py.


@dataclass
class RenderedSample:
    """One output row, plus the per-pixel labels tests look at."""

    sample_id: str
    image: bytes
    boxes: list[list[float] | None]
    classes: list[str]
    block_ids: list[int]
    visible: list[float]
    present: list[bool]
    target_block_id: int
    centres_uv: np.ndarray | None = field(repr=False, default=None)  # (n, 2) projected block centres
    labels: np.ndarray | None = field(repr=False, default=None)  # (h, w) int16, -1 background (keep_labels)
    pixels: np.ndarray | None = field(repr=False, default=None)  # (h, w, 3) BGR before JPEG (keep_labels)

    def row(self) -> dict[str, Any]:
        """The parquet row (contract of data/renders/<id>.parquet)."""
        return {
            "sample_id": self.sample_id,
            "image": self.image,
            "boxes": self.boxes,
            "classes": self.classes,
            "block_ids": self.block_ids,
            "visible": self.visible,
            "present": self.present,
            "target_block_id": self.target_block_id,
        }


class BlockRenderer:
    """One off-screen renderer and scene for a worker; `set_background` once per photo, then
    `render` per sample. Meshes are built once per (class, texture variant) and reused."""

    def __init__(self, cfg: RenderConfig, seed: int):
        self.cfg, self.seed = cfg, int(seed)
        w, h = cfg.output_size
        self.renderer = pyrender.OffscreenRenderer(w, h)
        self.scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.3, 0.3, 0.3])
        self.texture = pyrender.Texture(source=grain_atlas(seed, cfg.grain), source_channels="RGB")
        self.meshes: dict[tuple[str, str, int], pyrender.Mesh] = {}
        self.light = pyrender.DirectionalLight(color=np.ones(3), intensity=1.0)
        self.light_node = self.scene.add(self.light)
        self.cam_node = None
        self.block_nodes: list[pyrender.Node] = []
        self._uploaded: set[pyrender.Mesh] = set()
        self._region: tuple[int, int, int, int] | None = None
        self.renderer._renderer._read_main_framebuffer = self._read_region
        self.full_frame = False  # True: draw and read back the whole frame (same pixels, slower)
        self.photo: np.ndarray | None = None

    def close(self) -> None:
        self.renderer.delete()

    def set_background(
        self,
        photo_bgr: np.ndarray,
        K: np.ndarray,
        rvec: Sequence[float] | np.ndarray,
        tvec: Sequence[float] | np.ndarray,
    ) -> None:
        """Use this undistorted photo (any size; resized to the output size, area resampling) and
        its calibration (K of the photo, board -> OpenCV camera)."""
        w, h = self.cfg.output_size
        src = (photo_bgr.shape[1], photo_bgr.shape[0])
        self.photo = cv2.resize(photo_bgr, (w, h), interpolation=cv2.INTER_AREA)
        self.photo_mean = float(self.photo.mean())
        self.K = scale_intrinsics(np.asarray(K, float), src, (w, h))
        # core.camera.board_to_camera is annotated Sequence[float] but takes arrays as well (np.asarray)
        self.T = board_to_camera(rvec, tvec)
        centre, self.rays = pixel_rays(self.K, self.T, (w, h))
        self.ray_centre = centre.astype(np.float32)
        self.exposure = exposure_factor(self.photo, board_polygon(self.cfg.board, self.K, self.T))
        if self.cam_node is not None:
            self.scene.remove_node(self.cam_node)
        cam = pyrender.IntrinsicsCamera(
            fx=self.K[0, 0], fy=self.K[1, 1], cx=self.K[0, 2] + 0.5, cy=self.K[1, 2] + 0.5, znear=0.02, zfar=20.0
        )
        self.cam_node = self.scene.add(cam, pose=opengl_camera_pose(self.T))

    def _read_region(self, scene: pyrender.Scene, flags: int) -> tuple[np.ndarray, np.ndarray]:
        """Stands in for pyrender's Renderer._read_main_framebuffer (0.1.45) while a region is
        set: resolves and reads back only that region (colour RGBA and linear depth, the same
        conversions as pyrender's), instead of the whole frame; otherwise pyrender's own."""
        inner = self.renderer._renderer
        if self._region is None or not flags & pyrender.RenderFlags.RGBA:
            return type(inner)._read_main_framebuffer(inner, scene, flags)
        from OpenGL import GL

        x0, y0, x1, y1 = self._region
        h = inner._main_fb_dims[1]
        gy0, gy1, rw, rh = h - y1, h - y0, x1 - x0, y1 - y0  # GL rows count from the bottom
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, inner._main_fb_ms)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, inner._main_fb)
        GL.glBlitFramebuffer(x0, gy0, x1, gy1, x0, gy0, x1, gy1, GL.GL_COLOR_BUFFER_BIT, GL.GL_LINEAR)
        GL.glBlitFramebuffer(x0, gy0, x1, gy1, x0, gy0, x1, gy1, GL.GL_DEPTH_BUFFER_BIT, GL.GL_NEAREST)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, inner._main_fb)
        d = np.frombuffer(GL.glReadPixels(x0, gy0, rw, rh, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT), np.float32).reshape(
            rh, rw
        )[::-1]
        cam = scene.main_camera_node.camera
        zn, zf = cam.znear, cam.zfar
        ndc = 2.0 * d - 1.0
        depth = np.where(d < 1.0, (2.0 * zn * zf) / (zf + zn - ndc * (zf - zn)), 0.0).astype(np.float32)
        rgba = np.frombuffer(GL.glReadPixels(x0, gy0, rw, rh, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE), np.uint8).reshape(
            rh, rw, 4
        )[::-1]
        return rgba, depth

    def _scissor(self, region: tuple[int, int, int, int] | None) -> None:
        """Clear, draw and resolve only inside `region` (GL state of this renderer's context;
        pyrender never touches the scissor test); None turns it off again."""
        from OpenGL import GL

        self.renderer._platform.make_current()
        if region is None:
            GL.glDisable(GL.GL_SCISSOR_TEST)
        else:
            x0, y0, x1, y1 = region
            GL.glEnable(GL.GL_SCISSOR_TEST)
            GL.glScissor(x0, self.cfg.output_size[1] - y1, x1 - x0, y1 - y0)
        self.renderer._platform.make_uncurrent()

    def _keep_uploaded(self) -> None:
        """pyrender frees the GPU buffers of every mesh that left the scene since the last
        render and uploads them again when they come back; the block meshes are few and reused
        all the time, so tell it (private state of pyrender 0.1.45) that only meshes never seen
        are new, and nothing is to be freed."""
        inner = getattr(self.renderer, "_renderer", None)
        if inner is None or not hasattr(inner, "_meshes"):
            return
        meshes = self.scene.meshes
        inner._meshes = meshes & self._uploaded
        self._uploaded |= meshes

    def _mesh(self, shape: str, colour: str, variant: int) -> pyrender.Mesh:
        key = (shape, colour, int(variant))
        if key not in self.meshes:
            self.meshes[key] = block_mesh(
                shape, colour, variant, self.texture, self.cfg.board.block_size, self.cfg.roughness
            )
        return self.meshes[key]

    def build_scene(self, spec: SampleSpec, app: Appearance, transforms: np.ndarray) -> None:
        """Put the sample's blocks and light into the persistent scene."""
        for node in self.block_nodes:
            self.scene.remove_node(node)
        self.block_nodes = [
            self.scene.add(self._mesh(b.shape, b.colour, app.textures[i]), pose=transforms[i])
            for i, b in enumerate(spec.blocks)
        ]
        self.scene.ambient_light = np.full(3, app.ambient * self.exposure)
        self.light.intensity = app.intensity * self.exposure
        self.light.color = app.light_colour
        z = app.light_dir  # DirectionalLight shines along its node's -z
        x = np.cross([0.0, 0.0, 1.0], z)
        x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0])
        pose = np.eye(4)
        pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        self.scene.set_pose(self.light_node, pose)

    def render(
        self,
        spec: SampleSpec,
        app: Appearance | None = None,
        noise: BlockNoise | None = None,
        keep_labels: bool = False,
    ) -> RenderedSample:
        """Render one sample; appearance and noise default to the sample's own draws."""
        cfg, n = self.cfg, len(spec.blocks)
        if app is None:
            app = draw_appearance(self.seed, spec.sample_id, n, cfg)
        if noise is None:
            noise = block_noise(self.seed, spec.sample_id, spec.variant, n, cfg.noise)
        transforms = block_transforms(cfg.board, spec.blocks, noise)
        w, h = cfg.output_size
        size = cfg.board.block_size
        shapes = [b.shape for b in spec.blocks]
        verts = [local_vertices(s, size) @ transforms[i, :3, :3].T + transforms[i, :3, 3] for i, s in enumerate(shapes)]
        hulls = [hull_of(project(self.K, self.T, v)) for v in verts]
        shadows = [hull_of(project(self.K, self.T, shadow_polygons(v, app.light_dir))) for v in verts]
        # the part of the image the blocks and their shadows can touch: only it is read back
        allpts = np.concatenate(hulls + shadows) if n else np.zeros((1, 2))
        pad = int(np.ceil(3 * cfg.shadow_blur_px)) + 2
        x0, y0 = np.clip(np.floor(allpts.min(0)).astype(int) - pad, 0, [w, h])
        x1, y1 = np.clip(np.ceil(allpts.max(0)).astype(int) + pad + 1, 0, [w, h])
        if n == 0:
            x1, y1 = x0, y0
        if x1 > x0 and y1 > y0:
            self.build_scene(spec, app, transforms)
            self._keep_uploaded()
            if self.full_frame:  # pyrender's own whole-frame path (for comparison)
                rgba, depth = self.renderer.render(self.scene, flags=pyrender.RenderFlags.RGBA)
                rgba, depth = rgba[y0:y1, x0:x1], depth[y0:y1, x0:x1]
            else:
                self._region = (int(x0), int(y0), int(x1), int(y1))
                self._scissor(self._region)
                try:
                    rgba, depth = self.renderer.render(self.scene, flags=pyrender.RenderFlags.RGBA)
                finally:
                    self._region = None
                    self._scissor(None)

        assert self.photo is not None, "set_background before render"
        img = adjust_photo(self.photo, app.contrast, app.lightness, self.photo_mean)
        labels_img = np.full((h, w), -1, np.int16) if keep_labels else None
        boxes: list[list[float] | None] = [None] * n
        visible = [0.0] * n
        present = [False] * n
        if x1 > x0 and y1 > y0:
            windows = []
            for hull in hulls:
                lo = np.clip(np.floor(hull.min(0)).astype(int) - 1, [x0, y0], [x1, y1])
                hi = np.clip(np.ceil(hull.max(0)).astype(int) + 2, [x0, y0], [x1, y1])
                windows.append((lo[0], lo[1], hi[0], hi[1]))
            label, below = label_pixels(depth, (x0, y0), self.ray_centre, self.rays, transforms, shapes, size, windows)
            # composite the render (alpha = coverage); the table hides what is below the board,
            # including the anti-aliased rim of such parts (hence the dilation)
            a = rgba[..., 3].astype(np.float32) * (1.0 / 255.0)
            if below.any():
                hide = cv2.dilate(below.view(np.uint8), np.ones((3, 3), np.uint8)) > 0
                a[hide & (label < 0)] = 0.0
            # The depth buffer holds one MSAA sample per pixel, off the pixel centre: make the
            # silhouettes follow coverage instead (>= half covered), so boxes are not biased.
            label[a < 0.5] = -1
            gap = (a >= 0.5) & (label < 0) & ~below
            if gap.any():
                grown = cv2.dilate((label + 1).astype(np.uint8), np.ones((3, 3), np.uint8))
                label[gap] = grown[gap].astype(np.int16) - 1
            # cast shadows on the photo (under the blocks, which are composited on top)
            sh = np.zeros((y1 - y0, x1 - x0), np.float32)
            for poly in shadows:
                cv2.fillConvexPoly(
                    sh, np.round((poly - [x0, y0]) * 16).astype(np.int32), 1.0, lineType=cv2.LINE_AA, shift=4
                )
            sh = cv2.GaussianBlur(sh, (0, 0), cfg.shadow_blur_px)
            region = img[y0:y1, x0:x1].astype(np.float32)
            region *= (1.0 - app.shadow * sh)[..., None]
            fg = rgba[..., 2::-1].astype(np.float32)  # RGB -> BGR
            region += (fg - region) * a[..., None]
            img[y0:y1, x0:x1] = np.clip(region + 0.5, 0, 255).astype(np.uint8)
            for i in range(n):  # the window grown by the 1 px the gap filling may have added
                wx0, wy0 = max(windows[i][0] - 1, x0), max(windows[i][1] - 1, y0)
                wx1, wy1 = min(windows[i][2] + 1, x1), min(windows[i][3] + 1, y1)
                r, c = np.nonzero(label[wy0 - y0 : wy1 - y0, wx0 - x0 : wx1 - x0] == i)
                if len(r) == 0:
                    continue
                boxes[i] = [
                    float(c.min() + wx0),
                    float(r.min() + wy0),
                    float(c.max() + 1 + wx0),
                    float(r.max() + 1 + wy0),
                ]
                area = float(cv2.contourArea(hulls[i]))
                visible[i] = float(min(1.0, len(r) / area)) if area > 0 else 1.0
                present[i] = True
            if keep_labels:
                assert labels_img is not None  # made above when keep_labels
                labels_img[y0:y1, x0:x1] = label
        ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        if not ok:
            raise RuntimeError(f"JPEG encoding failed for sample {spec.sample_id}")
        cents = np.array(
            [transforms[i, :3, :3] @ centroid_offset(s, size) + transforms[i, :3, 3] for i, s in enumerate(shapes)]
        ).reshape(-1, 3)
        centres = project(self.K, self.T, cents)
        return RenderedSample(
            sample_id=spec.sample_id,
            image=jpeg.tobytes(),
            boxes=boxes,
            classes=[b.class_name for b in spec.blocks],
            block_ids=[b.block_id for b in spec.blocks],
            visible=visible,
            present=present,
            target_block_id=int(spec.target_block_id),
            centres_uv=centres,
            labels=labels_img,
            pixels=img if keep_labels else None,
        )
