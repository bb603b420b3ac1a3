"""Stage `calibrate`: intrinsics, undistorted photo and board pose of each background.

    python -m pipeline.calibrate [ID ...]          # default: every id in backgrounds.ids
    python -m pipeline.calibrate --contact-sheet reports/backgrounds.png

dvc.yaml runs it as a `foreach` over the ids (`calibrate@bg03` = `python -m pipeline.calibrate
bg03`), so a changed photo recalibrates only itself. Intrinsics shared by all photos come from
one place every instance reads the same way:
- `calibrate.intrinsics: views` (default): cv2.calibrateCamera over the calibration views listed
  in data/backgrounds/views/views.json (the synthetic camera's dedicated shots, a user's lab
  shots, or - when a user has none - the photos themselves, in which case a changed photo changes
  the views and so, legitimately, every instance). The computation is deterministic, so every
  instance gets identical K and dist without a shared intermediate file.
- `calibrate.intrinsics: known`: K and dist given in `calibrate.known` (views are ignored).
Per photo: corners detected in the photo, undistorted with (K, dist); the photo is undistorted
with cv2.undistort(img, K, dist) and no new camera matrix, so data/calibration/<id>.png is an
ideal pinhole image with intrinsics K; rvec/tvec come from PnP-RANSAC on the undistorted corners
(dist = 0) and hold for that image. Corner ordering: see datagen/calibration/.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from core.board import Board
from core.cli import stage_main
from core.errors import InputError
from core.files import remove_stale_temps, write_bytes, write_json
from core.log import Stopwatch, get_logger
from core.params import ParamsError
from datagen import calibration as cal
from pipeline.params import backgrounds as backgrounds_params
from pipeline.params import calibrate as calibrate_params
from pipeline.params import load_params

BACKGROUNDS = Path("data/backgrounds")
OUT = Path("data/calibration")
log = get_logger("calibrate")


def photo_label(bg_id: str, backgrounds: Path = BACKGROUNDS) -> str:
    """How a message names photo `bg_id`: the user's file it was copied from (backgrounds'
    sources.json: id -> original file or "synthetic") beside its copy in data/backgrounds/, or
    the copy alone (synthetic photos; no sources.json). Only messages read it, so it is no dep."""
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


def shared_intrinsics(cfg: dict[str, Any], board: Board, image_size: tuple[int, int]) -> cal.Intrinsics:
    """The camera's K and dist as `calibrate.intrinsics` says (module docstring)."""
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
        return cal.Intrinsics(K, dist, float("nan"), [], {}, [])
    listing = BACKGROUNDS / "views" / "views.json"
    if not listing.is_file():
        raise InputError(listing, "views list", "missing (run the backgrounds stage first)")
    entries = json.loads(listing.read_text())["views"]
    views = [(e["file"], read_image(listing.parent / e["file"])) for e in entries]
    for name, img in views:
        if img.shape[1::-1] != image_size:
            raise InputError(
                listing.parent / name,
                "image size",
                f"{img.shape[1]} x {img.shape[0]} differs from the photos' {image_size}",
            )
    try:
        intr = cal.calibrate_intrinsics(views, board, int(cfg["min_views"]))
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


def calibrate_one(bg_id: str, intr: cal.Intrinsics, board: Board, cfg: dict[str, Any]) -> dict[str, Any]:
    """Calibrate data/backgrounds/<id>.png and write data/calibration/<id>.json and .png."""
    img = read_image(BACKGROUNDS / f"{bg_id}.png")
    path = photo_label(bg_id)  # errors name the user's photo (inputs/photos/...) when there is one
    pnp = cfg["pnp"]
    try:
        record, und, orient = cal.calibrate_photo(
            img,
            intr.K,
            intr.dist,
            board,
            threshold_px=float(pnp["reproj_threshold_px"]),
            confidence=float(pnp["confidence"]),
            iterations=int(pnp["iterations"]),
        )
    except cal.BoardNotFound as e:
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
    write_bytes(OUT / f"{bg_id}.png", buf.tobytes())
    write_json(OUT / f"{bg_id}.json", record)
    log.info(
        "%s: %s, %d/%d inliers, RMSE %.3f px, lines straight to %.2f px, camera at %s (board frame) -> %s",
        bg_id,
        record["detector"],
        record["inliers"],
        record["n_corners"],
        record["reproj_rmse_px"],
        record["line_straightness_px"],
        np.round(record["camera_in_board"], 3).tolist(),
        OUT / f"{bg_id}.json",
    )
    return record


def write_contact_sheet(path: Path, ids: Sequence[str], val: set[str], board: Board) -> None:
    """reports/backgrounds.png: every undistorted background with corners and board axes."""
    tiles = []
    for bg_id in ids:
        rec = json.loads((OUT / f"{bg_id}.json").read_text())
        und = read_image(OUT / f"{bg_id}.png")
        label = (
            f"{bg_id} {'val' if bg_id in val else 'train'}  rmse {rec['reproj_rmse_px']:.2f}px  {rec['orientation']}"
        )
        tiles.append(cal.draw_check(und, rec, board, label))
    ok, buf = cv2.imencode(".png", cal.contact_sheet(tiles, tile_w=480), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    write_bytes(path, buf.tobytes())
    log.info("wrote contact sheet %s (%d backgrounds)", path, len(tiles))


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="calibrate background photos")
    ap.add_argument("ids", nargs="*", help="background ids (default: all in params)")
    ap.add_argument("--contact-sheet", type=Path, help="only draw this contact sheet from data/calibration")
    args = ap.parse_args(argv)
    clock = Stopwatch()
    params = load_params(backgrounds_params.SECTION, calibrate_params.SECTION)
    bg, cfg = params["backgrounds"], params["calibrate"]
    board = Board.from_params(bg["board"])
    # Explicit ids (one per DVC foreach instance) are not checked against backgrounds.ids, so
    # that the instances need not depend on that param; a missing photo is an error anyway.
    ids = args.ids or list(bg["ids"])
    if args.contact_sheet:
        write_contact_sheet(args.contact_sheet, ids, set(bg["val"]), board)
        return
    log.info("read params.yaml: %d ids, intrinsics=%s", len(ids), cfg["intrinsics"])
    for stale in remove_stale_temps(OUT, [f"{i}{ext}" for i in ids for ext in (".json", ".png")], legacy=True):
        log.info("removed %s, left by an interrupted run", stale)
    first = read_image(BACKGROUNDS / f"{ids[0]}.png")
    intr = shared_intrinsics(cfg, board, (first.shape[1], first.shape[0]))
    for bg_id in tqdm(ids, desc="calibrate", disable=len(ids) == 1):
        calibrate_one(bg_id, intr, board, cfg)
    log.info("calibrated %d photos in %.1f s", len(ids), clock.seconds)


if __name__ == "__main__":
    stage_main("calibrate", main)
