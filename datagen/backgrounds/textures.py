"""Procedural textures of table tops, walls and floors (float32 RGB in [0, 1], rows = v,
columns = u)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

TABLE_KINDS = ("wood", "laminate", "cloth", "melamine", "linoleum")


def fbm(
    rng: np.random.Generator,
    shape: tuple[int, int],
    cells: float,
    octaves: int = 5,
    gain: float = 0.5,
    stretch: tuple[float, float] = (1.0, 1.0),
) -> np.ndarray:
    """Fractal value noise in [0, 1]: `cells` features across the larger side at octave 0;
    `stretch` (u, v) > 1 elongates features along that axis (wood grain, fibres)."""
    h, w = shape
    out = np.zeros(shape, np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        n = cells * 2**o
        gw = max(2, int(round(n * w / max(h, w) / stretch[0])) + 1)
        gh = max(2, int(round(n * h / max(h, w) / stretch[1])) + 1)
        small = rng.random((gh, gw), dtype=np.float32)
        out += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= gain
    out /= total
    lo, hi = np.percentile(out.ravel()[::97], [1, 99])  # a subsample: sorting 5 M values is slow
    return np.clip((out - np.float32(lo)) / np.float32(max(hi - lo, 1e-6)), 0, 1).astype(np.float32)


def _lerp(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray, t: np.ndarray) -> np.ndarray:
    """RGB image a + (b - a) t, channel by channel (a broadcast over (h, w, 3) is ~10x slower)."""
    t = np.asarray(t, np.float32)
    if t.ndim < 2:
        return np.asarray(a, np.float32) + (np.asarray(b, np.float32) - np.asarray(a, np.float32)) * t
    return cv2.merge([np.float32(ac) + np.float32(bc - ac) * t for ac, bc in zip(map(float, a), map(float, b))])


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    """An RGB colour in [0, 1] from hue (degrees), saturation and value."""
    px = np.array([[[int(h / 2) % 180, int(s * 255), int(v * 255)]]], dtype=np.uint8)
    return cv2.cvtColor(px, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255


def wood_texture(rng: np.random.Generator, shape: tuple[int, int], plank_px: int) -> np.ndarray:
    """Planks with warped growth rings, fine stretched grain, per-plank tint and dark seams."""
    h, w = shape
    light = _hsv(rng.uniform(18, 34), rng.uniform(0.5, 0.75), rng.uniform(0.6, 0.88))
    dark = light * np.float32(rng.uniform(0.55, 0.75))
    yy = np.arange(h, dtype=np.float32)[:, None]
    n_planks = h // plank_px + 1
    # each plank its own ring pattern: shift the warp field per plank
    warp = fbm(rng, shape, 3, 4, stretch=(4, 1)) * 5.0 + (yy // plank_px) * 1.7
    rings = (0.5 + 0.5 * np.sin(2 * np.pi * (yy / rng.uniform(25, 60) + warp))) ** 3
    grain = fbm(rng, shape, 90, 3, stretch=(30, 1))
    t = np.clip(0.35 + 0.4 * grain + 0.25 * (1 - rings), 0, 1)
    img = _lerp(dark, light, t)
    tint = rng.uniform(0.85, 1.1, n_planks).astype(np.float32)
    row = tint[(yy // plank_px).astype(int).ravel()] * np.where((yy.ravel() % plank_px) < 2, 0.5, 1.0)
    img *= row.astype(np.float32)[:, None, None]  # per-plank tint and dark seams, one factor per row
    return np.clip(img, 0, 1)


def laminate_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Plastic laminate: one colour, fine speckle, faint cloudy variation."""
    base = _hsv(rng.uniform(0, 360), rng.uniform(0.1, 0.45), rng.uniform(0.45, 0.8))
    cloud = fbm(rng, shape, 4, 4)
    speck = rng.random(shape, dtype=np.float32)
    t = 0.92 + 0.1 * cloud + 0.06 * (speck - 0.5)
    return np.clip(base * t[..., None], 0, 1)


def cloth_texture(rng: np.random.Generator, shape: tuple[int, int], period: float) -> np.ndarray:
    """Woven tablecloth: warp and weft threads with uneven thickness and a few folds."""
    h, w = shape
    base = _hsv(rng.uniform(0, 360), rng.uniform(0.35, 0.75), rng.uniform(0.35, 0.7))
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    warp = 0.5 + 0.5 * np.sin(2 * np.pi * u / period)
    weft = 0.5 + 0.5 * np.sin(2 * np.pi * v / period)
    thread_u = rng.uniform(0.85, 1.1, w).astype(np.float32)[None, :]
    thread_v = rng.uniform(0.85, 1.1, h).astype(np.float32)[:, None]
    weave = 0.75 + 0.25 * (warp * thread_u + weft * thread_v) / 2
    folds = 0.85 + 0.15 * fbm(rng, shape, 3, 3, stretch=(1, 4))
    return np.clip(base * (weave * folds)[..., None], 0, 1)


def melamine_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Near-white melamine with smudges: low contrast against the sheet's white margin."""
    base = np.float32(rng.uniform(0.78, 0.9)) * _hsv(rng.uniform(30, 60), 0.06, 1.0)
    smudge = fbm(rng, shape, 8, 5)
    return np.clip(base * (0.95 + 0.07 * smudge)[..., None], 0, 1)


def linoleum_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Speckled linoleum: a base colour with flecks of two other colours."""
    base = _hsv(rng.uniform(0, 360), rng.uniform(0.15, 0.45), rng.uniform(0.4, 0.7))
    img = np.broadcast_to(base, (*shape, 3)).copy()
    for _ in range(2):
        fleck = _hsv(rng.uniform(0, 360), rng.uniform(0.1, 0.5), rng.uniform(0.2, 0.95))
        mask = fbm(rng, shape, 220, 2) > rng.uniform(0.8, 0.9)
        img[mask] = fleck
    return np.clip(img * (0.93 + 0.1 * fbm(rng, shape, 5, 3))[..., None], 0, 1)


def table_texture(rng: np.random.Generator, kind: str, shape: tuple[int, int]) -> np.ndarray:
    """One of TABLE_KINDS."""
    if kind == "wood":
        return wood_texture(rng, shape, plank_px=int(rng.uniform(0.12, 0.2) * shape[0]))
    if kind == "laminate":
        return laminate_texture(rng, shape)
    if kind == "cloth":
        return cloth_texture(rng, shape, period=rng.uniform(3.5, 5.0))
    if kind == "melamine":
        return melamine_texture(rng, shape)
    if kind == "linoleum":
        return linoleum_texture(rng, shape)
    raise ValueError(f"unknown table kind {kind!r}; expected one of {TABLE_KINDS}")


_WORDS = (
    "LAB",
    "ROBOT",
    "NICO",
    "SEMINAR",
    "Neural Nets",
    "Exit",
    "Vision",
    "2019",
    "Talk",
    "Grasping",
    "Poster",
    "Hamburg",
    "Deep Learning",
    "WTM",
    "Meeting 10:00",
)


def wall_texture(rng: np.random.Generator, shape: tuple[int, int], metres: float) -> np.ndarray:
    """Painted wall with posters, a whiteboard or a notice board; `metres` = wall width."""
    h, w = shape
    paint = _hsv(rng.uniform(0, 360), rng.uniform(0.03, 0.25), rng.uniform(0.65, 0.9))
    img = paint * (0.94 + 0.08 * fbm(rng, shape, 6, 4))[..., None]
    img = np.ascontiguousarray(np.clip(img, 0, 1) * 255).astype(np.uint8)  # cv2 text needs uint8

    def c8(rgb: Any) -> list[float]:
        return [float(x) * 255 for x in rgb]

    ppm = w / metres
    for _ in range(int(rng.integers(2, 6))):
        pw, ph = int(rng.uniform(0.35, 1.0) * ppm), int(rng.uniform(0.45, 0.9) * ppm)
        x0, y0 = int(rng.uniform(0, w - pw)), int(rng.uniform(0.1 * h, 0.6 * h))
        kind = rng.integers(3)
        if kind == 0:  # poster: coloured panel, title and text lines
            bg = _hsv(rng.uniform(0, 360), rng.uniform(0.2, 0.8), rng.uniform(0.5, 0.95))
            cv2.rectangle(img, (x0, y0), (x0 + pw, y0 + ph), c8(bg), -1)
            cv2.rectangle(
                img,
                (x0 + pw // 10, y0 + ph // 3),
                (x0 + pw // 2, y0 + 2 * ph // 3),
                c8(_hsv(rng.uniform(0, 360), 0.6, 0.6)),
                -1,
            )
            cv2.putText(
                img,
                str(rng.choice(_WORDS)),
                (x0 + pw // 12, y0 + ph // 5),
                cv2.FONT_HERSHEY_SIMPLEX,
                pw / 400,
                c8((0.1, 0.1, 0.1)),
                max(1, pw // 150),
            )
            for k in range(5):
                yl = y0 + ph // 3 + k * ph // 12
                cv2.line(img, (x0 + pw // 2 + 10, yl), (x0 + pw - 10, yl), c8((0.2, 0.2, 0.2)), 2)
        elif kind == 1:  # whiteboard with scribbles
            cv2.rectangle(img, (x0, y0), (x0 + pw, y0 + ph), c8((0.6, 0.6, 0.62)), -1)
            cv2.rectangle(img, (x0 + 6, y0 + 6), (x0 + pw - 6, y0 + ph - 6), c8((0.93, 0.94, 0.95)), -1)
            for _ in range(6):
                pts = np.stack(
                    [rng.uniform(x0 + 20, x0 + pw - 20, 5), rng.uniform(y0 + 20, y0 + ph - 20, 5)], 1
                ).astype(np.int32)
                col: tuple[float, float, float] | np.ndarray = [(0.1, 0.2, 0.7), (0.7, 0.1, 0.1), (0.1, 0.1, 0.1)][
                    int(rng.integers(3))
                ]
                cv2.polylines(img, [pts], False, c8(col), 3)
        else:  # cork notice board with pinned notes
            cv2.rectangle(img, (x0, y0), (x0 + pw, y0 + ph), c8((0.6, 0.45, 0.3)), -1)
            for _ in range(8):
                nw, nh = int(rng.uniform(0.08, 0.2) * ppm), int(rng.uniform(0.1, 0.25) * ppm)
                nx, ny = int(rng.uniform(x0, x0 + pw - nw)), int(rng.uniform(y0, y0 + ph - nh))
                col = _hsv(rng.uniform(0, 360), rng.uniform(0, 0.5), rng.uniform(0.8, 1.0))
                cv2.rectangle(img, (nx, ny), (nx + nw, ny + nh), c8(col), -1)
    # skirting board
    cv2.rectangle(img, (0, int(0.95 * h)), (w, h), c8(paint * 0.5), -1)
    return img.astype(np.float32) / 255


def floor_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Parquet, carpet or tiles."""
    kind = int(rng.integers(3))
    if kind == 0:
        return wood_texture(rng, shape, plank_px=max(8, shape[0] // 20))
    if kind == 1:
        base = _hsv(rng.uniform(0, 360), rng.uniform(0.1, 0.4), rng.uniform(0.25, 0.5))
        return np.clip(base * (0.8 + 0.3 * fbm(rng, shape, 200, 3))[..., None], 0, 1)
    img = laminate_texture(rng, shape)
    step = shape[0] // 8
    img[::step, :] *= 0.6
    img[:, ::step] *= 0.6
    return img
