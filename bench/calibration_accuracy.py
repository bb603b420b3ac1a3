"""Calibration accuracy against the synthetic ground truth, for every background.

    python -m bench.calibration_accuracy      # after `dvc repro calibrate` (synthetic source)

Prints per photo: board rotation / translation error, reprojection RMSE, line straightness in the
undistorted photo (corners re-detected there); the worst of each against the targets (0.3 deg,
3 mm, 0.5 px, 1 px); and, measured in the same run, two baselines: the pose without undistortion
(PnP on the raw corners with the same K, dist ignored) and corner detection with
findChessboardCornersSB instead of the default detector (accuracy and time). Writes the figures as
JSON to reports/bench/calibration_accuracy.json (`--json PATH` elsewhere).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import cast

import cv2
import numpy as np

from bench.figures import write_figures
from core.board import Board
from datagen import calibration as cal
from pipeline.params.all_sections import load_all_params

TARGETS = {"rot_deg": 0.3, "trans_mm": 3.0, "rmse_px": 0.5, "straight_px": 1.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="PATH",
        help="where to write the figures (default reports/bench/calibration_accuracy.json)",
    )
    args = ap.parse_args()
    params = load_all_params()
    board = Board.from_params(params["backgrounds"]["board"])
    ids = params["backgrounds"]["ids"]
    bg, cdir = Path("data/backgrounds"), Path("data/calibration")
    missing = [i for i in ids if not (bg / "truth" / f"{i}.json").is_file() or not (cdir / f"{i}.json").is_file()]
    if missing:
        sys.exit(
            f"missing ground truth or calibration for {missing}: "
            "run `dvc repro calibrate` with backgrounds.source: synthetic"
        )
    rows, base, t_default, t_sb = [], [], 0.0, 0.0
    err_default: list[float] = []
    err_sb: list[float] = []
    photos = []
    print(
        f"{'id':5s} {'rot deg':>8s} {'trans mm':>9s} {'rmse px':>8s} {'straight':>9s} | "
        f"no-undistort: {'rot':>6s} {'mm':>6s} {'rmse':>6s}"
    )
    for i in ids:
        truth = json.loads((bg / "truth" / f"{i}.json").read_text())
        rec = json.loads((cdir / f"{i}.json").read_text())
        rot, trans = cal.pose_errors(rec, truth)
        # written by the calibrate stage with the json checked above; cv2 stubs: imread may give None
        und = cast(np.ndarray, cv2.imread(str(cdir / f"{i}.png"), cv2.IMREAD_GRAYSCALE))
        again, _ = cal.detect_corners(und, board)
        straight = cal.line_straightness(again, board.squares - 1)
        rows.append((rot, trans * 1000, rec["reproj_rmse_px"], straight))
        # baseline 1: same K, distortion ignored
        K = np.array(rec["K"])
        raw = np.array(rec["corners_distorted_px"])
        pose = cal.solve_pose(board.inner_corners(), raw, K, 50.0, 0.999, 200)
        brot, btrans = cal.pose_errors({"rvec": pose.rvec, "tvec": pose.tvec}, truth)
        base.append((brot, btrans * 1000, pose.rmse_px))
        photos.append(
            {
                "id": i,
                "rot_deg": rot,
                "trans_mm": trans * 1000,
                "rmse_px": rec["reproj_rmse_px"],
                "straight_px": straight,
                "no_undistort": {"rot_deg": brot, "trans_mm": btrans * 1000, "rmse_px": pose.rmse_px},
            }
        )
        print(
            f"{i:5s} {rot:8.3f} {trans * 1000:9.2f} {rec['reproj_rmse_px']:8.3f} {straight:9.2f} | "
            f"{'':14s}{brot:6.3f} {btrans * 1000:6.2f} {pose.rmse_px:6.2f}"
        )
        # baseline 2: detector accuracy and time against the projected truth corners
        gray = cast(np.ndarray, cv2.imread(str(bg / f"{i}.png"), cv2.IMREAD_GRAYSCALE))  # the synthetic photo
        px, _ = cv2.projectPoints(
            board.inner_corners(),
            np.array(truth["rvec"]),
            np.array(truth["tvec"]),
            np.array(truth["K"]),
            np.array(truth["dist"]),
        )
        px = px.reshape(-1, 2)
        t0 = time.perf_counter()
        c, _ = cal.detect_corners(gray, board)
        t_default += time.perf_counter() - t0
        t0 = time.perf_counter()
        ok, csb = cv2.findChessboardCornersSB(gray, board.pattern_size, flags=cal.SB_FLAGS)
        t_sb += time.perf_counter() - t0
        for pts, acc in ((c, err_default), (csb.reshape(-1, 2) if ok else None, err_sb)):
            if pts is not None:
                acc.extend(np.linalg.norm(pts[:, None] - px[None], axis=2).min(axis=1))
    worst = np.max(rows, axis=0)
    bworst = np.max(base, axis=0)
    print()
    worst_figures = {}
    for (key, target), value in zip(TARGETS.items(), worst):
        passed = bool(value <= target)
        print(
            f"worst {key:12s} {value:8.3f}  target {target:5.2f}  {'PASS' if passed else 'FAIL'}  "
            f"({value / target:.2f} of target)"
        )
        worst_figures[key] = {"value": value, "target": target, "pass": passed, "of_target": value / target}
    bratio = [bworst[k] / max(worst[k], 1e-9) for k in range(3)]
    print(
        f"without undistortion: worst rot {bworst[0]:.3f} deg ({bratio[0]:.0f}x), "
        f"trans {bworst[1]:.2f} mm ({bratio[1]:.0f}x), rmse {bworst[2]:.2f} px ({bratio[2]:.0f}x)"
    )
    rd, rs = np.sqrt(np.mean(np.square(err_default))), np.sqrt(np.mean(np.square(err_sb)))
    ms_default, ms_sb = t_default / len(ids) * 1000, t_sb / len(ids) * 1000
    err_ratio, time_ratio = rs / rd, t_sb / max(t_default, 1e-9)
    print(
        f"corner error vs truth: default detector {rd:.3f} px RMS in {ms_default:.0f} ms/photo; "
        f"findChessboardCornersSB {rs:.3f} px RMS in {ms_sb:.0f} ms/photo "
        f"(SB/default: error {err_ratio:.2f}x, time {time_ratio:.0f}x)"
    )
    path = write_figures(
        "calibration_accuracy",
        {
            "photos": photos,
            "worst": worst_figures,
            "without_undistortion": {
                "worst_rot_deg": bworst[0],
                "worst_trans_mm": bworst[1],
                "worst_rmse_px": bworst[2],
                "x_rot": bratio[0],
                "x_trans": bratio[1],
                "x_rmse": bratio[2],
            },
            "corners": {
                "default_rms_px": rd,
                "default_ms_per_photo": ms_default,
                "sb_rms_px": rs,
                "sb_ms_per_photo": ms_sb,
                "sb_over_default_error": err_ratio,
                "sb_over_default_time": time_ratio,
            },
        },
        args.json,
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
