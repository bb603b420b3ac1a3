"""Calibrating the backgrounds stage's photos: the intrinsics every photo shares (as
`calibrate.intrinsics` says), each photo's board pose and undistorted image, the contact sheet."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from core.board import Board
from core.errors import InputError
from core.files import write_bytes, write_json
from core.log import get_logger
from core.params import ParamsError
from datagen.calibration.camera import Intrinsics, calibrate_intrinsics, calibrate_photo
from datagen.calibration.checks import contact_sheet, draw_check
from datagen.calibration.corners import BoardNotFound

log = get_logger("calibrate")


def photo_label(bg_id: str, backgrounds: Path) -> str:
    """How a message names photo `bg_id`: the user's file it was copied from (backgrounds'
    sources.json: id -> original file or "synthetic") beside its copy in `backgrounds`, or the
    copy alone (synthetic photos; no sources.json). Only messages read it, so it is no dep."""
    copy = backgrounds / f"{bg_id}.png"
    try:
        source = json.loads((backgrounds / "sources.json").read_text()).get(bg_id)
    except (OSError, ValueError, AttributeError):
        source = None
    if not source or source == "synthetic":
        return str(copy)
    return f"{source} (copied to {copy})"


def read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "image", "missing or not readable (run the backgrounds stage first)")
    return img


def shared_intrinsics(cfg: dict[str, Any], board: Board, image_size: tuple[int, int], views: Path) -> Intrinsics:
    """The camera's K and dist as `calibrate.intrinsics` says: `known` from the params, `views`
    by cv2.calibrateCamera over the views listed in `views`/views.json."""
    mode = cfg["intrinsics"]
    if mode == "known":
        known = cfg["known"]
        if known is None:
            raise ParamsError(
                "calibrate.known",
                "null: expected {K: 3 x 3, dist: [k1, k2, p1, p2, k3]} with calibrate.intrinsics: known",
            )
        K = np.asarray(known["K"], float).reshape(3, 3)
        dist = np.asarray(known["dist"], float).ravel()
        log.info("intrinsics: known, from params.yaml calibrate.known")
        return Intrinsics(K, dist, float("nan"), [], {}, [])
    listing = views / "views.json"
    if not listing.is_file():
        raise InputError(listing, "views list", "missing (run the backgrounds stage first)")
    entries = json.loads(listing.read_text())["views"]
    shots = [(e["file"], read_image(listing.parent / e["file"])) for e in entries]
    for name, img in shots:
        if img.shape[1::-1] != image_size:
            raise InputError(
                listing.parent / name,
                "image size",
                f"{img.shape[1]} x {img.shape[0]} differs from the photos' {image_size}",
            )
    try:
        intr = calibrate_intrinsics(shots, board, int(cfg["min_views"]))
    except ValueError as e:
        raise InputError(listing, "calibration views", str(e)) from e
    log.info(
        "intrinsics: calibrateCamera over %d views of %s: rms %.3f px, fx %.2f fy %.2f cx %.2f cy %.2f",
        len(intr.views_used),
        listing.parent,
        intr.rms_px,
        intr.K[0, 0],
        intr.K[1, 1],
        intr.K[0, 2],
        intr.K[1, 2],
    )
    for name, why in intr.views_skipped.items():
        log.warning("skipped view %s: %s", name, why)
    return intr


def calibrate_background(
    bg_id: str, intr: Intrinsics, board: Board, cfg: dict[str, Any], backgrounds: Path, out: Path
) -> dict[str, Any]:
    """Calibrate `backgrounds`/<id>.png and write `out`/<id>.json (the record) and .png (the
    undistorted photo); returns the record."""
    img = read_image(backgrounds / f"{bg_id}.png")
    path = photo_label(bg_id, backgrounds)  # errors name the user's photo (inputs/photos/...) when there is one
    pnp = cfg["pnp"]
    try:
        record, und, orient = calibrate_photo(
            img,
            intr.K,
            intr.dist,
            board,
            threshold_px=float(pnp["reproj_threshold_px"]),
            confidence=float(pnp["confidence"]),
            iterations=int(pnp["iterations"]),
        )
    except BoardNotFound as e:
        raise InputError(
            path,
            f"checkerboard {board.pattern_size[0]}x{board.pattern_size[1]} inner corners",
            f"not found; tried: {'; '.join(e.tried)}",
        ) from e
    except ValueError as e:
        raise InputError(path, "board pose", str(e)) from e
    max_rmse = float(cfg["max_rmse_px"])
    if record["reproj_rmse_px"] > max_rmse:
        raise InputError(
            path,
            "board pose",
            f"reprojection RMSE {record['reproj_rmse_px']:.3f} px exceeds calibrate.max_rmse_px = {max_rmse}",
        )
    if orient.ambiguous:
        log.warning("%s: camera nearly above the board centre line; the 180-degree orientation is uncertain", bg_id)
    record.update(
        {
            "intrinsics_source": cfg["intrinsics"],
            "intrinsics_rms_px": intr.rms_px,
            "views_used": intr.views_used,
            "views_skipped": intr.views_skipped,
            "orientation_rejected": orient.rejected,
            "undistorted_image": f"{bg_id}.png",
        }
    )
    ok, buf = cv2.imencode(".png", und, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    write_bytes(out / f"{bg_id}.png", buf.tobytes())
    write_json(out / f"{bg_id}.json", record)
    log.info(
        "%s: %s, %d/%d inliers, RMSE %.3f px, lines straight to %.2f px, camera at %s (board frame) -> %s",
        bg_id,
        record["detector"],
        record["inliers"],
        record["n_corners"],
        record["reproj_rmse_px"],
        record["line_straightness_px"],
        np.round(record["camera_in_board"], 3).tolist(),
        out / f"{bg_id}.json",
    )
    return record


def write_contact_sheet(path: Path, ids: Sequence[str], val: set[str], board: Board, calibration: Path) -> None:
    """Every undistorted background of `calibration` with its corners and board axes, as one PNG."""
    tiles = []
    for bg_id in ids:
        rec = json.loads((calibration / f"{bg_id}.json").read_text())
        und = read_image(calibration / f"{bg_id}.png")
        label = (
            f"{bg_id} {'val' if bg_id in val else 'train'}  rmse {rec['reproj_rmse_px']:.2f}px  {rec['orientation']}"
        )
        tiles.append(draw_check(und, rec, board, label))
    ok, buf = cv2.imencode(".png", contact_sheet(tiles, tile_w=480), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    write_bytes(path, buf.tobytes())
    log.info("wrote contact sheet %s (%d backgrounds)", path, len(tiles))
