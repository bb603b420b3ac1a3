"""Real photos into the backgrounds folder: each id's photo found and checked (a truncated or
damaged file, a wrong aspect or a too small photo is an error naming it), resized to the
photos' size, copied with the lab's calibration views (or the photos themselves as views)."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from core.errors import InputError
from core.files import write_bytes, write_json
from core.log import get_logger

PHOTO_SIZE = (1920, 1080)
PHOTO_EXTS = (".png", ".jpg", ".jpeg")
MIN_PHOTO_SIZE = (640, 360)  # smaller photos (upscaled to PHOTO_SIZE) are too coarse for the board's corners
log = get_logger("backgrounds")


def encode_png(img_bgr: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img_bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def find_photo(folder: Path, bg_id: str) -> Path:
    """<folder>/<id>.png|.jpg|.jpeg (exactly one)."""
    hits = [folder / f"{bg_id}{ext}" for ext in PHOTO_EXTS if (folder / f"{bg_id}{ext}").is_file()]
    hits += [p for p in folder.glob(f"{bg_id}.*") if p.suffix.lower() in PHOTO_EXTS and p not in hits]
    if not hits:
        raise InputError(folder, f"photo {bg_id}", f"no {bg_id}.png/.jpg/.jpeg in the folder")
    if len(hits) > 1:
        raise InputError(folder, f"photo {bg_id}", f"several candidates: {sorted(p.name for p in hits)}")
    return hits[0]


def check_decodes(path: Path) -> None:
    """Refuse a file that does not decode cleanly: a truncated or damaged image (what libjpeg or
    libpng only warns about is an error here, since the decoder fills what it lost with grey)."""
    from PIL import Image, ImageFile

    ImageFile.LOAD_TRUNCATED_IMAGES = False
    try:
        with Image.open(path) as im:
            im.load()
    except Image.UnidentifiedImageError as e:
        raise InputError(path, "image", "cannot be read as an image") from e
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        raise InputError(path, "image", f"truncated or damaged: {e}") from e
    if path.suffix.lower() in (".jpg", ".jpeg"):  # the end-of-image marker, maybe followed by padding
        with open(path, "rb") as f:
            f.seek(max(0, path.stat().st_size - 65536))
            if b"\xff\xd9" not in f.read():
                raise InputError(path, "image", "truncated or damaged: the JPEG has no end-of-image marker")


def load_photo(path: Path, size: tuple[int, int] = PHOTO_SIZE) -> tuple[np.ndarray, str | None]:
    """A BGR photo at `size`; 16:9 photos of another size, at least MIN_PHOTO_SIZE, are resized
    (the returned note says so)."""
    check_decodes(path)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "image", "cannot be read as an image")
    h, w = img.shape[:2]
    if (w, h) == size:
        return img, None
    if abs(w * size[1] - h * size[0]) > max(w, h) * 0.002:
        raise InputError(path, "image size", f"{w} x {h} is not {size[0]}:{size[1]} (need {size[0]} x {size[1]})")
    if w < MIN_PHOTO_SIZE[0] or h < MIN_PHOTO_SIZE[1]:
        raise InputError(
            path,
            "image size",
            f"{w} x {h} is too small to calibrate: need at least {MIN_PHOTO_SIZE[0]} x {MIN_PHOTO_SIZE[1]} "
            f"(the photos are used at {size[0]} x {size[1]})",
        )
    interp = cv2.INTER_AREA if w > size[0] else cv2.INTER_CUBIC
    return cv2.resize(img, size, interpolation=interp), f"resized from {w} x {h}"


def unnamed_files(folder: Path, used: Sequence[Path]) -> list[str]:
    """The files directly in the photos folder that no id of backgrounds.ids names."""
    used_names = {p.name for p in used}
    return sorted(p.name for p in folder.iterdir() if p.is_file() and p.name not in used_names)


def import_photos(folder: Path, ids: Sequence[str], out: Path) -> dict[str, Any]:
    """Copy user photos (and views, or the photos as views) into `out`; returns the manifest.

    Every photo and view is read and checked before anything is written: a bad one leaves `out`
    as it was."""
    if not folder.is_dir():
        raise InputError(folder, "backgrounds.source", "folder does not exist")
    notes: dict[str, str] = {}
    sources: dict[str, str] = {}
    photos: dict[str, bytes] = {}
    paths = [find_photo(folder, bg_id) for bg_id in ids]
    unnamed = unnamed_files(folder, paths)
    if unnamed:
        shown = ", ".join(unnamed[:20]) + (f", ... ({len(unnamed)} in all)" if len(unnamed) > 20 else "")
        log.warning("%s: %d files no id of backgrounds.ids names, not imported: %s", folder, len(unnamed), shown)
    for bg_id, path in zip(ids, tqdm(paths, desc="read photos"), strict=True):
        img, note = load_photo(path)
        sources[bg_id] = str(path)
        if note:
            notes[bg_id] = note
        photos[bg_id] = encode_png(img)
    vdir = folder / "views"
    view_files = sorted(p for p in vdir.glob("*") if p.suffix.lower() in PHOTO_EXTS) if vdir.is_dir() else []
    view_pngs: dict[str, bytes] = {}
    for p in tqdm(view_files, desc="read views"):
        img, _ = load_photo(p)
        view_pngs[f"{p.stem}.png"] = encode_png(img)
    if out.exists():  # our own output: stale photos, views or truth must not survive a rerun
        log.info("every photo read; removing the previous %s/", out)
        shutil.rmtree(out)
    for bg_id, path in zip(ids, paths, strict=True):
        write_bytes(out / f"{bg_id}.png", photos[bg_id])
        note = notes.get(bg_id)
        log.info("read %s -> %s%s", path, out / f"{bg_id}.png", f" ({note})" if note else "")
    views = []
    if view_files:
        for p in view_files:
            name = f"{p.stem}.png"
            write_bytes(out / "views" / name, view_pngs[name])
            views.append({"file": name, "source": str(p)})
        origin = f"{len(views)} calibration views from {vdir}"
    else:
        for bg_id in ids:
            name = f"{bg_id}.png"
            write_bytes(out / "views" / name, photos[bg_id])
            views.append({"file": name, "source": f"photo {bg_id}"})
        origin = "no views folder: the photos themselves serve as calibration views (intrinsics shared by all)"
    log.info("views: %s", origin)
    write_json(out / "views" / "views.json", {"views": views, "origin": origin})
    write_sources(out, sources)
    return {"source": str(folder), "ids": list(ids), "views": len(views), "views_origin": origin, "resized": notes}


def write_sources(out: Path, sources: dict[str, str]) -> None:
    """out/sources.json: each id's original file (or "synthetic"), for later stages' messages."""
    write_json(out / "sources.json", sources)
