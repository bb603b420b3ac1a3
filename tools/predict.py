"""Predict with a trained model: the six joint angles and the detected blocks for one image and
one sentence, and a picture of them.

    python -m tools.predict --checkpoint models/ --image img.jpg --text "pick up the red cube"
    python -m tools.predict ... --calibration data/calibration/bg12.json --out prediction.jpg

Prints the angles (rad and deg) and the detections; writes the image with the boxes and the
predicted target drawn. The predicted target is the detection the predicted grasp reaches: with
`--calibration` (the photo's board pose, data/calibration/<id>.json) the angles go through
MuJoCo forward kinematics and the grasp point is projected into the image; the target is the
detection whose box centre lies nearest to it. Without a calibration the grasp point cannot be
placed in the image, and the target shown is the best-scoring detection of the colour (and
shape) the sentence names first (marked as such).

A calibration is checked against the image before it is used: its photo's aspect ratio, and the
board where its pose places it (light squares brighter than dark ones, the white margin bright);
another photo's camera is refused with the figures (`--skip-board-check` to use it anyway).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from core.board import Board
from core.camera import read_calibration
from core.errors import InputError
from model.predict import draw, format_prediction, load_image, predict, project_board_points, to_input

OUT_FORMATS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")  # what --out may name (OpenCV writes them)
ASPECT_TOLERANCE = 0.01  # a calibration fits an image whose aspect ratio is within 1 % of its photo's
# the board where a calibration places it: light squares this much brighter than dark ones (grey
# levels; 148-178 measured with each image's own calibration, <= 104 with another camera's where the
# margin also fits) and this share of the white margin around the squares bright
MIN_SQUARE_CONTRAST = 60.0
MIN_MARGIN_BRIGHT = 0.85


def check_calibration_fits(path: str, calib: dict, width: int, height: int) -> None:
    """Refuse a calibration of a photo whose aspect ratio is not the image's: the image cannot
    be that photo resized, so its camera (K scaled to the image) would place the grasp wrongly."""
    cw, ch = (int(v) for v in calib["image_size"])
    got, want = width / height, cw / ch
    if abs(got / want - 1) > ASPECT_TOLERANCE:
        raise InputError(
            path,
            "image_size",
            f"the calibrated photo is {cw} x {ch} (aspect {want:.3f}), the image {width} x {height} (aspect "
            f"{got:.3f}): not a resized copy of that photo; pass the calibration of the image's own photo",
        )


def board_fit(gray: np.ndarray, calib: Mapping[str, Any], board: Board) -> tuple[float, float]:
    """(light minus dark squares' median grey, share of the margin brighter than their midpoint)
    at the places where `calib` projects the board's square centres and a ring through its white
    margin, in an image made by resizing the calibrated photo. A periodic pattern alone fits a
    camera off by two squares; the margin does not."""
    n, s = board.squares, board.square_size
    ij = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2)
    dark = ij.sum(1) % 2 == 0  # square (i, j) is dark when i + j is even (core.board)
    t = np.linspace(0, n * s, 4 * n + 1)[1:-1]
    near, far = np.full_like(t, -board.margin / 2), np.full_like(t, n * s + board.margin / 2)
    ring = np.concatenate([np.stack(p, 1) for p in ((t, near), (t, far), (near, t), (far, t))])
    h, w = gray.shape

    def grey_at(xy: np.ndarray) -> np.ndarray:
        uv = project_board_points(calib, np.concatenate([xy, np.zeros((len(xy), 1))], 1), (w, h))
        out = np.full(len(uv), np.nan)
        for q in np.flatnonzero((uv[:, 0] >= 1) & (uv[:, 0] < w - 1) & (uv[:, 1] >= 1) & (uv[:, 1] < h - 1)):
            x, y = int(round(uv[q, 0])), int(round(uv[q, 1]))
            out[q] = np.median(gray[y - 1 : y + 2, x - 1 : x + 2])
        return out

    squares, margin = grey_at((ij + 0.5) * s), grey_at(ring)
    if np.isnan(squares).all() or np.isnan(margin).all():
        return float("nan"), 0.0
    light, dark_grey = np.nanmedian(squares[~dark]), np.nanmedian(squares[dark])
    return float(light - dark_grey), float(np.mean(margin > (light + dark_grey) / 2))


def check_board_fits(path: str, gray: np.ndarray, calib: Mapping[str, Any], board: Board) -> None:
    """Refuse a calibration whose board pose does not match the board seen in the image (another
    photo's camera of the same size would place the grasp elsewhere)."""
    contrast, margin = board_fit(gray, calib, board)
    if not (contrast >= MIN_SQUARE_CONTRAST and margin >= MIN_MARGIN_BRIGHT):
        raise InputError(
            path,
            "board pose",
            f"the board is not where this calibration places it in the image: light minus dark squares "
            f"{contrast:.0f} grey levels (>= {MIN_SQUARE_CONTRAST:.0f} expected), bright margin "
            f"{margin:.0%} (>= {MIN_MARGIN_BRIGHT:.0%}); pass the calibration of the image's own photo "
            f"(or --skip-board-check)",
        )


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.predict", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="models/ folder or a model.pt file")
    ap.add_argument("--image", required=True)
    ap.add_argument("--text", required=True, help="the sentence naming the target block")
    ap.add_argument("--out", help="output image (default: <image>.prediction.jpg beside the image)")
    ap.add_argument("--score", type=float, default=0.3, help="detections below this score are not shown")
    ap.add_argument("--calibration", help="data/calibration/<id>.json of the image's photo: places the grasp point")
    ap.add_argument("--params", default="params.yaml", help="backgrounds.board (board placement) with --calibration")
    ap.add_argument("--device", default="cpu")
    ap.add_argument(
        "--skip-board-check", action="store_true", help="use --calibration even where the board does not match it"
    )
    a = ap.parse_args(argv)
    out = Path(a.out) if a.out else Path(a.image).with_suffix(".prediction.jpg")
    if out.suffix.lower() not in OUT_FORMATS:
        shown = out.suffix or "no extension"
        print(f"error: --out {out}: {shown} is not an image format ({', '.join(OUT_FORMATS)})", file=sys.stderr)
        return 2
    from evaluation.devices import device_problem

    problem = device_problem(a.device)
    if problem:
        print(f"error: --device {a.device}: {problem}; use cpu", file=sys.stderr)
        return 2
    import cv2

    from model.checkpoint import load

    notes: list[str] = []
    try:
        model = load(a.checkpoint, a.device)
        image = load_image(a.image, notes)
        to_input(image, model.config.input_size, notes)  # refuses what it cannot use; says what it does
        for note in notes:
            print(f"note: {a.image}: {note}", file=sys.stderr)
        from model.vocab import Tokenizer

        words = Tokenizer.split(a.text)
        unknown = [w for w in words if w not in model.tokenizer.stoi]
        if words and 2 * len(unknown) > len(words):  # the model would read little but <unk> tokens
            shown = ", ".join(repr(w) for w in list(dict.fromkeys(unknown))[:8])
            print(
                f"warning: {len(unknown)} of {len(words)} words are not in the model's vocabulary "
                f"({shown}{', ...' if len(set(unknown)) > 8 else ''}): the sentence can hardly name a "
                f"block (the vocabulary holds the {len(model.tokenizer) - 2} words of the training "
                f"sentences)",
                file=sys.stderr,
            )
        calib = grasp_point = None
        if a.calibration:
            from datagen.ik import Robot
            from pipeline.params import backgrounds as backgrounds_params
            from pipeline.params import load_params

            calib = read_calibration(a.calibration)
            check_calibration_fits(a.calibration, calib, image.shape[1], image.shape[0])
            board = Board.from_params(load_params(backgrounds_params.SECTION, path=a.params)["backgrounds"]["board"])
            if not a.skip_board_check:
                check_board_fits(a.calibration, cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), calib, board)
            grasp_point = Robot(board).fk_board
        pred = predict(model, image, a.text, a.score, calib, grasp_point, a.device)
    except (InputError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_prediction(pred))
    pic = draw(
        image, pred.boxes, pred.labels, pred.scores, pred.class_names, pred.target, pred.grasp_px, caption=a.text
    )
    from core.files import atomic_path

    with atomic_path(out) as tmp:
        ok, buf = cv2.imencode(out.suffix.lower(), cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
        if not ok:
            print(f"error: cannot encode {out}", file=sys.stderr)
            return 2
        tmp.write_bytes(buf.tobytes())
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
