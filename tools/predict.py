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
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from core.camera import read_calibration
from core.errors import InputError
from model.predict import draw, format_prediction, load_image, predict, to_input

OUT_FORMATS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")  # what --out may name (OpenCV writes them)
ASPECT_TOLERANCE = 0.01  # a calibration fits an image whose aspect ratio is within 1 % of its photo's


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
            from core.board import Board
            from datagen.robot import Robot
            from pipeline.params import backgrounds as backgrounds_params
            from pipeline.params import load_params

            calib = read_calibration(a.calibration)
            check_calibration_fits(a.calibration, calib, image.shape[1], image.shape[0])
            board = Board.from_params(load_params(backgrounds_params.SECTION, path=a.params)["backgrounds"]["board"])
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
