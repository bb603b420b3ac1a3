"""Stage `calibrate`: intrinsics, undistorted photo and board pose of each background.

    python -m pipeline.calibrate --backgrounds BACKGROUNDS --out CALIBRATION [ID ...]   # default: every id
    python -m pipeline.calibrate --backgrounds BACKGROUNDS --out CALIBRATION --contact-sheet PNG

dvc.yaml runs it as a `foreach` over the ids (`calibrate@bg03` calibrates bg03 alone), so a
changed photo recalibrates only itself. Intrinsics shared by all photos come from
one place every instance reads the same way:
- `calibrate.intrinsics: views` (default): cv2.calibrateCamera over the calibration views listed
  in the backgrounds' views/views.json (the synthetic camera's dedicated shots, a user's lab
  shots, or - when a user has none - the photos themselves, in which case a changed photo changes
  the views and so, legitimately, every instance). The computation is deterministic, so every
  instance gets identical K and dist without a shared intermediate file.
- `calibrate.intrinsics: known`: K and dist given in `calibrate.known` (views are ignored).
Per photo: corners detected in the photo, undistorted with (K, dist); the photo is undistorted
with cv2.undistort(img, K, dist) and no new camera matrix, so the output <id>.png is an
ideal pinhole image with intrinsics K; rvec/tvec come from PnP-RANSAC on the undistorted corners
(dist = 0) and hold for that image. Corner ordering: see datagen/calibration/; the work: datagen/calibration/photos.py.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from core.board import Board
from core.cli import stage_main
from core.files import remove_stale_temps
from core.log import Stopwatch, get_logger
from datagen.calibration.photos import calibrate_background, read_image, shared_intrinsics, write_contact_sheet
from pipeline.params import backgrounds as backgrounds_params
from pipeline.params import calibrate as calibrate_params
from pipeline.params import load_params

log = get_logger("calibrate")


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="calibrate background photos")
    ap.add_argument("ids", nargs="*", help="background ids (default: all in params)")
    ap.add_argument("--backgrounds", type=Path, required=True, help="the backgrounds stage's folder")
    ap.add_argument("--out", type=Path, required=True, help="the calibration folder (<id>.json, <id>.png)")
    ap.add_argument("--contact-sheet", type=Path, help="only draw this contact sheet from the calibration folder")
    args = ap.parse_args(argv)
    clock = Stopwatch()
    params = load_params(backgrounds_params.SECTION, calibrate_params.SECTION)
    bg, cfg = params["backgrounds"], params["calibrate"]
    board = Board.from_params(bg["board"])
    # Explicit ids (one per DVC foreach instance) are not checked against backgrounds.ids, so
    # that the instances need not depend on that param; a missing photo is an error anyway.
    ids = args.ids or list(bg["ids"])
    if args.contact_sheet:
        write_contact_sheet(args.contact_sheet, ids, set(bg["val"]), board, args.out)
        return
    log.info("read params.yaml: %d ids, intrinsics=%s", len(ids), cfg["intrinsics"])
    for stale in remove_stale_temps(args.out, [f"{i}{ext}" for i in ids for ext in (".json", ".png")], legacy=True):
        log.info("removed %s, left by an interrupted run", stale)
    first = read_image(args.backgrounds / f"{ids[0]}.png")
    intr = shared_intrinsics(cfg, board, (first.shape[1], first.shape[0]), args.backgrounds / "views")
    for bg_id in tqdm(ids, desc="calibrate", disable=len(ids) == 1):
        calibrate_background(bg_id, intr, board, cfg, args.backgrounds, args.out)
    log.info("calibrated %d photos in %.1f s", len(ids), clock.seconds)


if __name__ == "__main__":
    stage_main("calibrate", main)
