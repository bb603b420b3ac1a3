"""The synthetic backgrounds: the photos, the calibration views and their ground truth,
rendered by this package's lab scenes and camera."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tqdm import tqdm

from core.board import Board
from core.errors import InputError
from core.files import write_bytes, write_json
from core.log import get_logger
from datagen.backgrounds.cameras import CameraModel
from datagen.backgrounds.photos import PHOTO_SIZE, encode_png, write_sources
from datagen.backgrounds.renderer import PhotoRenderer, Sensor
from datagen.backgrounds.shots import render_background, render_view

log = get_logger("backgrounds")


def synthesize(params: dict[str, Any], out: Path) -> dict[str, Any]:
    """Render the photos, the calibration views and their ground truth into `out`."""
    bg = params["backgrounds"]
    seed = int(params["seed"])
    board = Board.from_params(bg["board"])
    cam = CameraModel.from_params(bg["camera"])
    if tuple(cam.size) != PHOTO_SIZE:
        raise InputError("params.yaml", "backgrounds.camera.size", f"must be {list(PHOTO_SIZE)}")
    sensor = Sensor.from_params(bg["sensor"])
    ids, val, distract = list(bg["ids"]), set(bg["val"]), set(bg["distractors"])
    for key, group in (("val", val), ("distractors", distract)):
        unknown = sorted(group - set(ids))
        if unknown:
            raise InputError("params.yaml", f"backgrounds.{key}", f"ids not in backgrounds.ids: {unknown}")
    renderer = PhotoRenderer(cam, int(bg["supersample"]))
    log.info(
        "camera fx=%.1f fy=%.1f cx=%.1f cy=%.1f dist=%s; pinhole render %s",
        cam.K[0, 0],
        cam.K[1, 1],
        cam.K[0, 2],
        cam.K[1, 2],
        cam.dist.tolist(),
        renderer.render_size,
    )
    kinds = {}
    try:
        for index, bg_id in enumerate(tqdm(ids, desc="render backgrounds")):
            photo, truth = render_background(
                renderer, board, sensor, seed, bg_id, index, val=bg_id in val, distractors=bg_id in distract
            )
            write_bytes(out / f"{bg_id}.png", encode_png(photo[:, :, ::-1]))
            write_json(out / "truth" / f"{bg_id}.json", truth)
            kinds[bg_id] = {"table": truth["kind"], "split": truth["split"], "distractors": truth["distractors"]}
        views = []
        for k in tqdm(range(int(bg["calibration_views"])), desc="render calibration views"):
            photo, truth = render_view(renderer, board, sensor, seed, k)
            name = f"view{k:02d}.png"
            write_bytes(out / "views" / name, encode_png(photo[:, :, ::-1]))
            write_json(out / "truth" / "views" / f"view{k:02d}.json", truth)
            views.append({"file": name, "source": "synthetic"})
    finally:
        renderer.close()
    origin = f"{len(views)} synthetic calibration views of the same camera"
    write_sources(out, {bg_id: "synthetic" for bg_id in ids})
    write_json(out / "views" / "views.json", {"views": views, "origin": origin})
    return {"source": "synthetic", "ids": ids, "views": len(views), "views_origin": origin, "scenes": kinds}
