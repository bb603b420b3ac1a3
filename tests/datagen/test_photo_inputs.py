"""Issue 20, photos: a truncated or damaged photo is an error naming the file, a photo too small
to calibrate says so by size, `backgrounds` writes nothing until every photo is read, and the
files no id names are listed in the log."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.errors import InputError
from datagen.backgrounds import photos


def _photo(path: Path, size: tuple[int, int] = (1920, 1080)) -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)  # noise: no tiny JPEG
    cv2.imwrite(str(path), img)


@pytest.mark.parametrize("keep", [0.95, 0.5])
def test_truncated_jpeg_is_an_error_naming_the_file(tmp_path, keep):
    src = tmp_path / "photos"
    src.mkdir()
    _photo(src / "a.jpg")
    data = (src / "a.jpg").read_bytes()
    (src / "a.jpg").write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(InputError, match=r"a\.jpg: image: truncated or damaged"):
        photos.import_photos(src, ["a"], tmp_path / "out")


def test_truncated_png_is_an_error_naming_the_file(tmp_path):
    src = tmp_path / "photos"
    src.mkdir()
    _photo(src / "a.png", (640, 360))
    data = (src / "a.png").read_bytes()
    (src / "a.png").write_bytes(data[: int(len(data) * 0.95)])
    with pytest.raises(InputError, match=r"a\.png: image: truncated or damaged"):
        photos.import_photos(src, ["a"], tmp_path / "out")


def test_photo_too_small_to_calibrate_says_so_by_size(tmp_path):
    src = tmp_path / "photos"
    src.mkdir()
    _photo(src / "a.png", (320, 180))
    with pytest.raises(InputError, match=r"a\.png: image size: 320 x 180 is too small to calibrate: need at least 640"):
        photos.import_photos(src, ["a"], tmp_path / "out")


def test_nothing_written_until_every_photo_is_read(tmp_path):
    src, out = tmp_path / "photos", tmp_path / "out"
    src.mkdir()
    _photo(src / "a.png", (640, 360))
    (src / "b.png").write_bytes(b"not an image")
    out.mkdir()
    (out / "previous.png").write_bytes(b"kept")
    with pytest.raises(InputError, match=r"b\.png: image: cannot be read"):
        photos.import_photos(src, ["a", "b"], out)
    assert sorted(p.name for p in out.iterdir()) == ["previous.png"]  # neither removed nor half-written


def test_files_no_id_names_are_listed_in_the_log(tmp_path, caplog):
    src, out = tmp_path / "photos", tmp_path / "out"
    src.mkdir()
    _photo(src / "a.png", (640, 360))
    _photo(src / "bg99.png", (640, 360))
    (src / "notes.txt").write_text("x")
    photos.log.propagate = True
    try:
        with caplog.at_level(logging.WARNING, logger=photos.log.name):
            photos.import_photos(src, ["a"], out)
    finally:
        photos.log.propagate = False
    assert "2 files no id of backgrounds.ids names, not imported: bg99.png, notes.txt" in caplog.text
    assert sorted(p.name for p in out.iterdir() if p.is_file()) == ["a.png", "sources.json"]


def test_damaged_jpeg_is_an_error_naming_the_file(tmp_path):
    src = tmp_path / "photos"
    src.mkdir()
    img = cv2.GaussianBlur(np.random.default_rng(0).integers(0, 255, (1080, 1920, 3), dtype=np.uint8), (21, 21), 8)
    cv2.imwrite(str(src / "a.jpg"), img)
    b = bytearray((src / "a.jpg").read_bytes())
    m = len(b) // 2
    b[m : m + 64] = bytes(x ^ 0xFF for x in b[m : m + 64])  # 64 flipped bytes in the middle
    (src / "a.jpg").write_bytes(bytes(b))
    with pytest.raises(InputError, match=r"a\.jpg: image: truncated or damaged"):
        photos.import_photos(src, ["a"], tmp_path / "out")
