"""Predict with a trained model: the six joint angles and the detected blocks for one image and
one sentence, and a picture of them (the command line is `python -m tools.predict`).

The predicted target is the detection the predicted grasp reaches: given the photo's calibration
and a forward-kinematics function, the angles give the grasp point, which is projected into the
image; the target is the detection whose box centre lies nearest to it. Without them the grasp
point cannot be placed in the image, and the target shown is the best-scoring detection of the
colour (and shape) the sentence names first (marked as such).
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import torch

from core.blocks import COLOUR_WORDS, SHAPE_WORDS
from core.camera import board_to_camera, project, scale_intrinsics
from core.crop import Crop, board_crop
from core.errors import InputError
from core.joints import denormalise

# BGR drawing colours
_GT = (60, 200, 60)
_DET = (40, 160, 255)
_TARGET = (40, 40, 240)
_GRASP = (0, 215, 255)


@dataclass
class Prediction:
    joint_names: tuple[str, ...]
    joints_norm: np.ndarray  # (6,) in [0, 1]
    joints_rad: np.ndarray | None  # None when neither the checkpoint nor the caller knows the limits
    boxes: np.ndarray  # (N, 4) x1y1x2y2 in the pixels of the image passed in
    scores: np.ndarray
    labels: np.ndarray
    class_names: tuple[str, ...]
    target: int | None = None  # index into the detections
    target_reason: str = ""
    grasp_board: np.ndarray | None = None  # (3,) board frame, metres
    grasp_px: np.ndarray | None = None  # (2,) image pixels
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def joints_deg(self) -> np.ndarray | None:
        return None if self.joints_rad is None else np.degrees(self.joints_rad)


def load_image(path: str | os.PathLike, notes: list[str] | None = None) -> np.ndarray:
    """RGB uint8 (H, W, 3) from an image file (any format OpenCV reads). A greyscale image gets
    its grey copied to R, G and B, an alpha channel is dropped and 16-bit levels are scaled to 8
    bits; each such step is appended to `notes` when given (the model saw 8-bit colour only)."""
    import cv2

    notes = [] if notes is None else notes
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "image", "cannot be read as an image")
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) * (255.0 / 65535.0) + 0.5).astype(np.uint8)
        notes.append("16-bit levels scaled to 8 bits")
    elif img.dtype != np.uint8:
        raise InputError(path, "image", f"pixel type {img.dtype} (need 8- or 16-bit levels)")
    if img.ndim == 2 or img.shape[2] == 1:
        notes.append(
            "greyscale: its grey copied to R, G and B (the model was trained on colour "
            "images; colours cannot be told apart)"
        )
        return cv2.cvtColor(img.reshape(img.shape[:2]), cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        notes.append("alpha channel dropped")
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    if img.shape[2] != 3:
        raise InputError(path, "image", f"{img.shape[2]} channels (need 1, 3 or 4)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def to_input(
    image_rgb: np.ndarray,
    input_size: Sequence[int],
    notes: list[str] | None = None,
    max_aspect_factor: float = 1.5,
    min_side_fraction: float = 0.25,
) -> torch.Tensor:
    """RGB uint8 (H, W, 3) -> FloatTensor [3, h, w] in [0, 1] at the model's input size (area
    resampling, as the shard loader). Refuses (ValueError) an image whose aspect ratio is more
    than `max_aspect_factor` off the input's, or with a side below `min_side_fraction` of it (an
    upscaled thumbnail shows no blocks); appends what was done to `notes` when given (a changed
    aspect ratio stretches the image, which the model never saw)."""
    import cv2

    w, h = int(input_size[0]), int(input_size[1])
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ValueError(f"expected an RGB image (H, W, 3), got shape {image_rgb.shape}")
    iw, ih = image_rgb.shape[1], image_rgb.shape[0]
    if (iw, ih) != (w, h):
        got, want = iw / ih, w / h
        off = max(got, want) / min(got, want)
        if iw < min_side_fraction * w or ih < min_side_fraction * h:
            raise ValueError(
                f"image {iw} x {ih} is too small for the model's {w} x {h} input "
                f"(at least {int(np.ceil(min_side_fraction * w))} x "
                f"{int(np.ceil(min_side_fraction * h))})"
            )
        if off > max_aspect_factor:
            raise ValueError(
                f"image {iw} x {ih} (aspect {got:.2f}) is too far from the model's {w} x {h} "
                f"(aspect {want:.2f}) to be stretched; crop it to about {want:.2f}:1 first"
            )
        how = "upscaled" if iw < w or ih < h else "resized"
        text = f"{how} from {iw} x {ih} to the model's {w} x {h}"
        if off > 1.02:
            text += (
                f", stretched from aspect {got:.2f} to {want:.2f}: blocks look distorted and "
                f"the predictions are less reliable (crop to {want:.2f}:1 to avoid it)"
            )
        if notes is not None:
            notes.append(text)
        image_rgb = cv2.resize(image_rgb, (w, h), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(np.ascontiguousarray(image_rgb)).permute(2, 0, 1).float().div_(255.0)


def joint_limits_of(model: Any) -> tuple[tuple[str, ...], np.ndarray, np.ndarray] | None:
    """(names, lower, upper) stored in the checkpoint, or None."""
    lim = getattr(model, "joint_limits", None)
    if not lim:
        return None
    return tuple(lim["names"]), np.asarray(lim["lower"], float), np.asarray(lim["upper"], float)


def scaled_camera(calibration: Mapping[str, Any], image_size: Sequence[int]) -> dict[str, np.ndarray]:
    """{K, R, t} of an image of `image_size` (w, h) made by resizing the calibrated, undistorted
    photo (R, t board -> OpenCV camera)."""
    K = scale_intrinsics(np.asarray(calibration["K"], float), calibration["image_size"], image_size)
    T = board_to_camera(calibration["rvec"], calibration["tvec"])
    return {"K": K, "R": T[:3, :3], "t": T[:3, 3]}


def project_board_points(
    calibration: Mapping[str, Any], points_board: np.ndarray, image_size: Sequence[int]
) -> np.ndarray:
    """Board-frame points (..., 3) -> pixels (..., 2) of an image of `image_size` (w, h) made by
    resizing the calibrated, undistorted photo."""
    K = scale_intrinsics(np.asarray(calibration["K"], float), calibration["image_size"], image_size)
    return project(K, board_to_camera(calibration["rvec"], calibration["tvec"]), points_board)


def named_class(text: str, class_names: Sequence[str]) -> tuple[str | None, str | None]:
    """(colour, shape) the sentence names first (ETR's synonyms), shape None when unnamed."""
    low = " " + re.sub(r"[^a-z ]", " ", text.lower()) + " "
    colour = min(
        ((low.find(f" {w} "), c) for c, ws in COLOUR_WORDS.items() for w in ws if f" {w} " in low), default=(None, None)
    )[1]
    shape = min(
        ((low.find(f" {w} "), s) for s, ws in SHAPE_WORDS.items() for w in ws if f" {w} " in low), default=(None, None)
    )[1]
    return colour, {"cube": "cube", "prism": "pyramid"}.get(shape) if shape else None


def pick_target(pred: Prediction, text: str) -> None:
    """Set pred.target: nearest box centre to the projected grasp point, else the sentence's class."""
    if len(pred.boxes) == 0:
        pred.target, pred.target_reason = None, "no detections"
        return
    if pred.grasp_px is not None:
        centres = (pred.boxes[:, :2] + pred.boxes[:, 2:]) / 2
        pred.target = int(np.argmin(np.linalg.norm(centres - pred.grasp_px, axis=1)))
        pred.target_reason = "detection nearest the predicted grasp point"
        return
    colour, shape = named_class(text, pred.class_names)
    if colour is None:
        pred.target, pred.target_reason = None, "the sentence names no colour (and no calibration given)"
        return
    ok = [
        i
        for i, k in enumerate(pred.labels)
        if pred.class_names[k].endswith("_" + colour) and (shape is None or pred.class_names[k].startswith(shape))
    ]
    if not ok:
        pred.target = None
        pred.target_reason = f"no detection of the named {colour} {shape or 'block'} (and no calibration given)"
        return
    pred.target = max(ok, key=lambda i: pred.scores[i])
    pred.target_reason = f"best {colour} {shape or 'block'} named in the sentence (no calibration: grasp point unknown)"


@torch.inference_mode()
def predict(
    model: Any,
    image_rgb: np.ndarray,
    text: str,
    score_threshold: float = 0.3,
    calibration: Mapping[str, Any] | None = None,
    grasp_point: Callable[[np.ndarray], np.ndarray] | None = None,
    device: str | torch.device | None = None,
) -> Prediction:
    """Joints and detections for one RGB image (any size; resized to the model's input) and one
    sentence; boxes come back in the pixels of `image_rgb`. `calibration` + `grasp_point` (joint
    angles in rad -> the grasp site in the board frame, e.g. `datagen.ik.Robot(board).fk_board`)
    place the predicted grasp point in the image (see the module doc)."""
    from model.checkpoint import encode
    from model.vocab import Tokenizer

    device = torch.device(device) if device is not None else next(model.parameters()).device
    n = len(Tokenizer.split(text))
    if n == 0:
        raise ValueError("empty sentence")
    if n > model.config.language.max_tokens:
        raise ValueError(f"the sentence has {n} words; the model takes at most {model.config.language.max_tokens}")
    from model.data import camera_vector, image_tensor_of

    W, H = model.config.input_size
    tokens, mask = encode(model.tokenizer, [text])
    camera = None
    region = model.config.board_region()
    if region is not None:
        # the board crop of this image, as the shard loader cuts it (core.crop)
        if calibration is None:
            raise ValueError("this model sees the board crop of an image: pass its calibration (--calibration)")
        if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
            raise ValueError(f"expected an RGB image (H, W, 3), got shape {image_rgb.shape}")
        size = (image_rgb.shape[1], image_rgb.shape[0])
        full = scaled_camera(calibration, size)
        crop = board_crop(full, size, region, (W, H))
        x = image_tensor_of(crop.apply(image_rgb)).to(device)
        camera = torch.from_numpy(camera_vector(crop.camera(full)))[None].to(device)
    else:
        x = to_input(image_rgb, (W, H)).to(device)
        crop = Crop(0.0, 0.0, W / image_rgb.shape[1], H / image_rgb.shape[0], (W, H))
        if model.config.visuomotor.camera:
            if calibration is None:
                raise ValueError("this model takes the camera of the image: pass its calibration (--calibration)")
            cam = camera_vector(scaled_camera(calibration, model.config.image_size))
            camera = torch.from_numpy(cam)[None].to(device)
    dets, joints = model([x], tokens.to(device), mask.to(device), camera=camera)
    d = dets[0]
    keep = d["scores"] >= score_threshold
    boxes = crop.boxes_from_crop(d["boxes"][keep].cpu().numpy().astype(float))
    qn = joints[0].cpu().numpy().astype(float)
    lim = joint_limits_of(model)
    if lim is None:
        from core import nico_arm

        lim = (nico_arm.JOINT_NAMES, np.asarray(nico_arm.JOINT_LOWER), np.asarray(nico_arm.JOINT_UPPER))
        source = "core.nico_arm (the checkpoint records no joint limits)"
    else:
        source = "checkpoint"
    names, lo, hi = lim
    pred = Prediction(
        tuple(names),
        qn,
        denormalise(qn, lo, hi),
        boxes,
        d["scores"][keep].cpu().numpy(),
        d["labels"][keep].cpu().numpy(),
        tuple(model.class_names),
        extra={"limits_from": source},
    )
    if calibration is not None and grasp_point is not None:
        assert pred.joints_rad is not None  # denormalised above
        pred.grasp_board = grasp_point(pred.joints_rad)
        pred.grasp_px = project_board_points(calibration, pred.grasp_board, (image_rgb.shape[1], image_rgb.shape[0]))
    pick_target(pred, text)
    return pred


def draw(
    image_rgb: np.ndarray,
    boxes: np.ndarray,
    labels: Sequence[int] | np.ndarray,
    scores: Sequence[float] | np.ndarray | None,
    class_names: Sequence[str],
    target: int | None = None,
    grasp_px: np.ndarray | None = None,
    gt_boxes: np.ndarray | None = None,
    target_px: np.ndarray | None = None,
    caption: str | None = None,
) -> np.ndarray:
    """RGB image with ground-truth boxes (green, optional), detections (orange, class and score),
    the predicted target (red, thick), the predicted grasp point (yellow cross) and the true
    target centre (green circle, optional)."""
    import cv2

    img = cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR)
    scale = max(img.shape[1] / 990.0, 0.4)
    font, fs = cv2.FONT_HERSHEY_SIMPLEX, 0.4 * scale
    th = max(1, int(round(scale)))
    for b in [] if gt_boxes is None else np.asarray(gt_boxes).reshape(-1, 4):
        cv2.rectangle(img, (int(b[0]), int(b[1])), (int(b[2]), int(b[3])), _GT, th)
    for i, (b, k) in enumerate(zip(np.asarray(boxes).reshape(-1, 4), labels)):
        colour = _TARGET if i == target else _DET
        cv2.rectangle(img, (int(b[0]), int(b[1])), (int(b[2]), int(b[3])), colour, 3 * th if i == target else th)
        text = class_names[int(k)] + ("" if scores is None else f" {float(scores[i]):.2f}")
        cv2.putText(img, text, (int(b[0]), max(10, int(b[1]) - 3)), font, fs, colour, th, cv2.LINE_AA)
    if target_px is not None and np.all(np.isfinite(target_px)):
        cv2.circle(img, (int(round(target_px[0])), int(round(target_px[1]))), int(7 * scale) + 2, _GT, 2 * th)
    if grasp_px is not None and np.all(np.isfinite(grasp_px)):
        cv2.drawMarker(
            img,
            (int(round(grasp_px[0])), int(round(grasp_px[1]))),
            _GRASP,
            cv2.MARKER_CROSS,
            int(18 * scale) + 4,
            2 * th,
        )
    if caption:
        cv2.putText(img, caption, (6, img.shape[0] - 8), font, fs * 1.1, (255, 255, 255), 3 * th, cv2.LINE_AA)
        cv2.putText(img, caption, (6, img.shape[0] - 8), font, fs * 1.1, (20, 20, 20), th, cv2.LINE_AA)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def format_prediction(pred: Prediction) -> str:
    """The printed report: angles (rad, deg), detections, target."""
    lines = ["joint angles:"]
    deg = cast(np.ndarray, pred.joints_deg)  # None only with joints_rad, where it is not read
    for k, name in enumerate(pred.joint_names):
        rad = "" if pred.joints_rad is None else f"{pred.joints_rad[k]:+.4f} rad  {deg[k]:+8.2f} deg  "
        lines.append(f"  {name:<13} {rad}(normalised {pred.joints_norm[k]:.4f})")
    lines.append(f"detections ({len(pred.boxes)}):")
    for i, (b, s, k) in enumerate(zip(pred.boxes, pred.scores, pred.labels)):
        mark = "  <- predicted target" if i == pred.target else ""
        lines.append(
            f"  {pred.class_names[int(k)]:<16} score {s:.3f}  "
            f"box [{b[0]:.1f}, {b[1]:.1f}, {b[2]:.1f}, {b[3]:.1f}]{mark}"
        )
    if pred.grasp_board is not None:
        g = pred.grasp_board
        px = cast(np.ndarray, pred.grasp_px)  # set together with grasp_board
        lines.append(
            f"grasp point (board frame): [{g[0]:.4f}, {g[1]:.4f}, {g[2]:.4f}] m; image [{px[0]:.1f}, {px[1]:.1f}] px"
        )
    lines.append(f"target: {pred.target_reason}")
    return "\n".join(lines)
