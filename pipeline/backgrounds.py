"""Stage `backgrounds`: the 15 background photos (1920 x 1080) of a checkerboard sheet on a table.

`backgrounds.source: synthetic` (default) renders them (datagen/backgrounds/) together with
`backgrounds.calibration_views` dedicated checkerboard views taken by the same simulated camera,
and writes the ground truth apart (truth/ in its folder, for tests and benchmarks only).

`backgrounds.source: <folder>` imports real photos instead: <folder>/<id>.png|.jpg|.jpeg for every
id in params, and optionally <folder>/views/*.png|.jpg, the lab's calibration shots of the same
camera. Without views, the photos themselves are copied as views, so the intrinsics come jointly
from all photos (then one changed photo legitimately recalibrates all). Photos of another 16:9
size are resized to 1920 x 1080 (views by the same factor); anything else is an error.

    python -m pipeline.backgrounds --out BACKGROUNDS

Outputs in BACKGROUNDS: <id>.png, views/*.png + views.json (the list `calibrate` uses),
truth/<id>.json and truth/views/*.json (synthetic only), manifest.json, sources.json (id -> the file it came from, or
"synthetic": `calibrate` names the user's file in its messages).
"""

from __future__ import annotations

import argparse
import shutil
from collections.abc import Sequence
from pathlib import Path

from core.cli import stage_main
from core.files import write_json
from core.log import Stopwatch, get_logger
from pipeline.params import backgrounds as backgrounds_params
from pipeline.params import load_params

log = get_logger("backgrounds")


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="the backgrounds folder")
    out = ap.parse_args(argv).out
    clock = Stopwatch()
    params = load_params(backgrounds_params.SECTION)
    bg = params["backgrounds"]
    source = str(bg["source"])
    log.info("read params.yaml: backgrounds.source=%s, %d ids", source, len(bg["ids"]))
    if source == "synthetic":
        from datagen.backgrounds.synthetic import synthesize  # pyrender/EGL only when rendering

        if out.exists():  # our own output: stale photos, views or truth must not survive a rerun
            log.info("removing the previous %s/", out)
            shutil.rmtree(out)
        manifest = synthesize(params, out)
    else:
        from datagen.backgrounds.photos import import_photos

        manifest = import_photos(Path(source), list(bg["ids"]), out)
    write_json(out / "manifest.json", manifest)
    log.info(
        "wrote %d photos and %d calibration views to %s/ in %.1f s",
        len(manifest["ids"]),
        manifest["views"],
        out,
        clock.seconds,
    )


if __name__ == "__main__":
    stage_main("backgrounds", main)
