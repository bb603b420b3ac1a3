"""Issue 20, `tools.predict`: a device that is not present, an `--out` that is not an image
format and a calibration of a photo of another aspect are each refused with one line."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from model.checkpoint import save_model
from model.network import build_model
from model.vocab import Tokenizer
from tests.fixtures.project import tiny_config
from tools.predict import main

SIZE = (248, 136)

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    tok = Tokenizer.build(["pick up the red cube"])
    cfg = tiny_config(input_size=SIZE, vocab_size=len(tok), max_tokens=8, fpn_channels=32)
    path = tmp_path_factory.mktemp("model") / "model.pt"
    save_model(path, build_model(cfg).eval(), cfg, tok, step=1)
    return path


@pytest.fixture
def image(tmp_path):
    path = tmp_path / "img.png"
    cv2.imwrite(str(path), np.random.default_rng(0).integers(0, 255, (SIZE[1], SIZE[0], 3), dtype=np.uint8))
    return path


def _run(capsys, *args):
    rc = main(list(args))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _predict(capsys, checkpoint, image, *extra, text="pick up the red cube"):
    """tools.predict on the fixture's checkpoint and image with `extra` arguments."""
    return _run(capsys, "--checkpoint", str(checkpoint), "--image", str(image), "--text", text, *extra)


@pytest.mark.parametrize("name", ["p.txt", "p"])
def test_out_that_is_not_an_image_format_is_refused_before_any_work(checkpoint, image, tmp_path, capsys, name):
    out = tmp_path / name
    rc, stdout, err = _predict(capsys, checkpoint, image, "--out", str(out))
    assert rc == 2 and stdout == "" and len(err.splitlines()) == 1
    assert f"--out {out}:" in err and "is not an image format" in err and not out.exists()


def test_out_writes_what_its_extension_says(checkpoint, image, tmp_path, capsys):
    out = tmp_path / "p.PNG"
    rc, _, _ = _predict(capsys, checkpoint, image, "--out", str(out))
    assert rc == 0 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("device", ["cuda", "cuda:0"])
def test_cuda_without_cuda_is_one_line(checkpoint, image, tmp_path, capsys, monkeypatch, device):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    rc, stdout, err = _predict(capsys, checkpoint, image, "--device", device, text="red cube")
    assert (
        rc == 2
        and stdout == ""
        and err
        == f"error: --device {device}: no CUDA device on this machine (torch.cuda.is_available() is false); use cpu\n"
    )


def test_calibration_of_a_photo_of_another_aspect_is_refused(checkpoint, image, tmp_path, capsys):
    calib = tmp_path / "c.json"
    K = [[1000.0, 0, 640], [0, 1000.0, 480], [0, 0, 1]]
    calib.write_text(json.dumps({"K": K, "rvec": [0, 0, 0], "tvec": [0, 0, 1], "image_size": [1280, 960]}))
    rc, stdout, err = _predict(capsys, checkpoint, image, "--calibration", str(calib), "--out", str(tmp_path / "o.jpg"))
    assert rc == 2 and stdout == "" and len(err.splitlines()) == 1
    assert f"{calib}: image_size: the calibrated photo is 1280 x 960 (aspect 1.333), the image 248 x 136" in err


def board_image(calib: dict, size: tuple[int, int] = (990, 540)) -> np.ndarray:
    """An RGB image of the board as `calib`'s camera sees it: grey table, white sheet, squares
    (i, j) dark where i + j is even."""
    from model.predict import project_board_points
    from tests.fixtures.project import BOARD

    img = np.full((size[1], size[0], 3), 110, np.uint8)
    n, s, m = BOARD.squares, BOARD.square_size, BOARD.margin

    def fill(x0: float, y0: float, x1: float, y1: float, grey: int) -> None:
        corners = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]])
        cv2.fillConvexPoly(img, np.round(project_board_points(calib, corners, size)).astype(np.int32), (grey,) * 3)

    fill(-m, -m, n * s + m, n * s + m, 235)
    for i in range(n):
        for j in range(n):
            if (i + j) % 2 == 0:
                fill(i * s, j * s, (i + 1) * s, (j + 1) * s, 30)
    return img


@pytest.mark.parametrize("shift_squares", [1, 2])
def test_a_calibration_whose_board_pose_does_not_fit_the_image_is_refused(checkpoint, tmp_path, capsys, shift_squares):
    """Issue 20: another photo's camera of the same size placed the grasp elsewhere without a word.
    A camera two squares to the side sees the squares' parity unchanged: the margin tells it."""
    from tests.fixtures.cameras import look_at_calibration
    from tests.fixtures.project import BOARD
    from tools.predict import board_fit

    own = look_at_calibration(BOARD)  # a 1920 x 1080 photo's camera
    # the same camera with the board moved by `shift_squares` squares along its x axis: it places
    # square (i, j) where the image shows square (i + shift_squares, j)
    rotation = cv2.Rodrigues(np.asarray(own["rvec"]))[0]
    shift = rotation @ np.array([BOARD.square_size * shift_squares, 0.0, 0.0])
    other = {**own, "tvec": (np.asarray(own["tvec"]) + shift).tolist()}
    rgb = board_image(own, (960, 540))  # the photo resized, as predict's images are
    image = tmp_path / "board.png"
    cv2.imwrite(str(image), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    contrast, margin = board_fit(gray, own, BOARD)
    assert contrast > 150 and margin > 0.95
    assert board_fit(gray, other, BOARD) != (contrast, margin)
    paths = {}
    for name, calib in (("own", own), ("other", other)):
        paths[name] = tmp_path / f"{name}.json"
        paths[name].write_text(json.dumps(calib))
    rc, stdout, err = _predict(capsys, checkpoint, image, "--calibration", str(paths["other"]))
    refusals = [line for line in err.splitlines() if not line.startswith("note:")]  # the resize note stays
    assert rc == 2 and stdout == "" and len(refusals) == 1
    assert f"{paths['other']}" in refusals[0] and "board pose" in refusals[0]
    assert "not where this calibration places it" in refusals[0]
    rc, stdout, err = _predict(capsys, checkpoint, image, "--calibration", str(paths["own"]))
    assert rc == 0, err
    rc, _, err = _predict(capsys, checkpoint, image, "--calibration", str(paths["other"]), "--skip-board-check")
    assert rc == 0, err
