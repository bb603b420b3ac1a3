"""Calibration accuracy against the synthetic ground truth, for every background.

    python bench/calibration_accuracy.py      # after `dvc repro calibrate` (synthetic source)

Prints per photo: board rotation / translation error, reprojection RMSE, line straightness in the
undistorted photo (corners re-detected there); the worst of each against the targets (0.3 deg,
3 mm, 0.5 px, 1 px); and, measured in the same run, two baselines: the pose without undistortion
(PnP on the raw corners with the same K, dist ignored) and corner detection with
findChessboardCornersSB instead of the default detector (accuracy and time).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline import calibration as cal  # noqa: E402
from pipeline.board import Board  # noqa: E402
from pipeline.params.all_sections import load_all_params  # noqa: E402

TARGETS = {"rot_deg": 0.3, "trans_mm": 3.0, "rmse_px": 0.5, "straight_px": 1.0}


def main() -> None:
    params = load_all_params()
    board = Board.from_params(params["backgrounds"]["board"])
    ids = params["backgrounds"]["ids"]
    bg, cdir = Path("data/backgrounds"), Path("data/calibration")
    missing = [i for i in ids if not (bg / "truth" / f"{i}.json").is_file() or not (cdir / f"{i}.json").is_file()]
    if missing:
        sys.exit(f"missing ground truth or calibration for {missing}: run `dvc repro calibrate` with backgrounds.source: synthetic")
    rows, base, t_default, t_sb, err_default, err_sb = [], [], 0.0, 0.0, [], []
    print(f"{'id':5s} {'rot deg':>8s} {'trans mm':>9s} {'rmse px':>8s} {'straight':>9s} | no-undistort: {'rot':>6s} {'mm':>6s} {'rmse':>6s}")
    for i in ids:
        truth = json.loads((bg / "truth" / f"{i}.json").read_text())
        rec = json.loads((cdir / f"{i}.json").read_text())
        rot, trans = cal.pose_errors(rec, truth)
        und = cv2.imread(str(cdir / f"{i}.png"), cv2.IMREAD_GRAYSCALE)
        again, _ = cal.detect_corners(und, board)
        straight = cal.line_straightness(again, board.squares - 1)
        rows.append((rot, trans * 1000, rec["reproj_rmse_px"], straight))
        # baseline 1: same K, distortion ignored
        K = np.array(rec["K"])
        raw = np.array(rec["corners_distorted_px"])
        pose = cal.solve_pose(board.inner_corners(), raw, K, 50.0, 0.999, 200)
        brot, btrans = cal.pose_errors({"rvec": pose.rvec, "tvec": pose.tvec}, truth)
        base.append((brot, btrans * 1000, pose.rmse_px))
        print(f"{i:5s} {rot:8.3f} {trans * 1000:9.2f} {rec['reproj_rmse_px']:8.3f} {straight:9.2f} | "
              f"{'':14s}{brot:6.3f} {btrans * 1000:6.2f} {pose.rmse_px:6.2f}")
        # baseline 2: detector accuracy and time against the projected truth corners
        gray = cv2.imread(str(bg / f"{i}.png"), cv2.IMREAD_GRAYSCALE)
        px, _ = cv2.projectPoints(board.inner_corners(), np.array(truth["rvec"]), np.array(truth["tvec"]),
                                  np.array(truth["K"]), np.array(truth["dist"]))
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
    for (key, target), value in zip(TARGETS.items(), worst):
        print(f"worst {key:12s} {value:8.3f}  target {target:5.2f}  {'PASS' if value <= target else 'FAIL'}  ({value / target:.2f} of target)")
    print(f"without undistortion: worst rot {bworst[0]:.3f} deg ({bworst[0] / max(worst[0], 1e-9):.0f}x), "
          f"trans {bworst[1]:.2f} mm ({bworst[1] / max(worst[1], 1e-9):.0f}x), rmse {bworst[2]:.2f} px ({bworst[2] / max(worst[2], 1e-9):.0f}x)")
    rd, rs = np.sqrt(np.mean(np.square(err_default))), np.sqrt(np.mean(np.square(err_sb)))
    print(f"corner error vs truth: default detector {rd:.3f} px RMS in {t_default / len(ids) * 1000:.0f} ms/photo; "
          f"findChessboardCornersSB {rs:.3f} px RMS in {t_sb / len(ids) * 1000:.0f} ms/photo "
          f"(SB/default: error {rs / rd:.2f}x, time {t_sb / max(t_default, 1e-9):.0f}x)")


if __name__ == "__main__":
    main()
