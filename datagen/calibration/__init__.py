"""Checkerboard calibration: corner detection, corner ordering in the board frame, intrinsics
(cv2.calibrateCamera), undistortion and the board pose by PnP-RANSAC.

Ordering rule (the board has 8 x 8 squares, so its 7 x 7 inner corners look the same under the
8 symmetries of the square; a detector's corner order is arbitrary among them). Of the 8
re-orderings of the detected grid we keep the one that
  1. puts square (0, 0) (and every square with i + j even) on a dark square of the photo,
  2. puts the camera above the board (camera centre z > 0 in the board frame; this rejects the
     4 mirror images), and
  3. puts the camera on the robot's side of the board: grid y grows towards the robot
     (core/board.py), so the camera centre has y > side / 2. Between the two orderings left
     (180 degrees apart) this is the only difference.
User photos must therefore be taken from the robot's half of the table, the side of the board
nearest NICO, like the paper's photos; a camera straight above the centre is ambiguous and gets
a warning in the log.
"""

from datagen.calibration.camera import (
    Intrinsics,
    Pose,
    calibrate_intrinsics,
    calibrate_photo,
    line_straightness,
    solve_pose,
    undistort_points,
)
from datagen.calibration.checks import contact_sheet, draw_check, pose_errors
from datagen.calibration.corners import SB_FLAGS, BoardNotFound, detect_corners, to_gray
from datagen.calibration.orientation import Orientation, grid_symmetries, resolve_orientation, square_parity_contrast

__all__ = [
    "BoardNotFound",
    "Intrinsics",
    "Orientation",
    "Pose",
    "SB_FLAGS",
    "calibrate_intrinsics",
    "calibrate_photo",
    "contact_sheet",
    "detect_corners",
    "draw_check",
    "grid_symmetries",
    "line_straightness",
    "pose_errors",
    "resolve_orientation",
    "solve_pose",
    "square_parity_contrast",
    "to_gray",
    "undistort_points",
]
