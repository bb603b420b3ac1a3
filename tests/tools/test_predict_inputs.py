"""`python -m tools.predict` on inputs a new user may pass: an image of another size or aspect,
greyscale, tiny, and sentences of words the model never saw. It says what it did or refuses."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from model.checkpoint import save_model
from model.network import build_model
from model.predict import load_image, to_input
from model.vocab import Tokenizer
from tests.fixtures.project import tiny_config
from tools.predict import main

SIZE = (248, 136)  # (W, H) of the tiny model's input

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    tok = Tokenizer.build(["pick up the red cube", "take the blue pyramid"])
    cfg = tiny_config(input_size=SIZE, vocab_size=len(tok), max_tokens=8, fpn_channels=32)
    path = tmp_path_factory.mktemp("model") / "model.pt"
    save_model(path, build_model(cfg).eval(), cfg, tok, step=1)
    return path


def _image(tmp_path, w, h, grey=False, name="img.png"):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (h, w) if grey else (h, w, 3), dtype=np.uint8)
    path = tmp_path / name
    cv2.imwrite(str(path), img)
    return path


def _run(checkpoint, image, text, tmp_path, capsys):
    rc = main(
        ["--checkpoint", str(checkpoint), "--image", str(image), "--text", text, "--out", str(tmp_path / "out.jpg")]
    )
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_image_of_the_input_size_passes_silently(checkpoint, tmp_path, capsys):
    rc, out, err = _run(checkpoint, _image(tmp_path, *SIZE), "pick up the red cube", tmp_path, capsys)
    assert rc == 0 and "joint angles" in out and err.strip() == ""
    assert (tmp_path / "out.jpg").is_file()


def test_other_aspect_is_stretched_and_said(checkpoint, tmp_path, capsys):
    rc, out, err = _run(checkpoint, _image(tmp_path, 640, 480), "pick up the red cube", tmp_path, capsys)
    assert rc == 0 and "joint angles" in out
    assert "resized from 640 x 480 to the model's 248 x 136" in err
    assert "stretched from aspect 1.33 to 1.82" in err


def test_same_aspect_is_resized_without_a_stretch_warning(checkpoint, tmp_path, capsys):
    rc, _, err = _run(checkpoint, _image(tmp_path, 990, 540), "pick up the red cube", tmp_path, capsys)
    assert rc == 0 and "resized from 990 x 540" in err and "stretched" not in err


@pytest.mark.parametrize(
    "w, h, says",
    [(4000, 100, "too far from the model's 248 x 136"), (8, 8, "too small for the model's 248 x 136 input")],
)
def test_unusable_sizes_are_refused(checkpoint, tmp_path, capsys, w, h, says):
    rc, out, err = _run(checkpoint, _image(tmp_path, w, h), "pick up the red cube", tmp_path, capsys)
    assert rc == 2 and out == "" and says in err and f"{w} x {h}" in err
    assert len(err.splitlines()) == 1 and not (tmp_path / "out.jpg").exists()


def test_greyscale_is_converted_and_said(checkpoint, tmp_path, capsys):
    path = _image(tmp_path, *SIZE, grey=True)
    notes: list[str] = []
    img = load_image(path, notes)
    assert img.shape == (SIZE[1], SIZE[0], 3) and np.array_equal(img[..., 0], img[..., 2])
    assert any("greyscale" in n for n in notes)
    rc, _, err = _run(checkpoint, path, "pick up the red cube", tmp_path, capsys)
    assert rc == 0 and "greyscale" in err


def test_unknown_words_warn(checkpoint, tmp_path, capsys):
    img = _image(tmp_path, *SIZE)
    rc, out, err = _run(checkpoint, img, "grab zorblax quux frobnicator", tmp_path, capsys)
    assert rc == 0 and "joint angles" in out
    assert "warning: 4 of 4 words are not in the model's vocabulary" in err and "'zorblax'" in err
    rc, _, err = _run(checkpoint, img, "take the red zorblax", tmp_path, capsys)  # 1 of 4: fine
    assert rc == 0 and "warning" not in err


def test_to_input_notes_and_refusals():
    notes: list[str] = []
    x = to_input(np.zeros((480, 640, 3), np.uint8), SIZE, notes)
    assert tuple(x.shape) == (3, SIZE[1], SIZE[0]) and len(notes) == 1 and "stretched" in notes[0]
    assert to_input(np.zeros((SIZE[1], SIZE[0], 3), np.uint8), SIZE, notes) is not None and len(notes) == 1
    with pytest.raises(ValueError, match="too far"):
        to_input(np.zeros((100, 4000, 3), np.uint8), SIZE)
