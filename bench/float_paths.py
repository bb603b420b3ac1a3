"""How far the data stages' floats move when a library takes another float path (docs/determinism.md).

    python -m bench.float_paths                       # every setting, bg00 and bg13
    python -m bench.float_paths --ids bg13 --settings Nehalem Nehalem-native

Each setting runs, in its own process, the calibrate stage's code on the given backgrounds and the
ik stage's grid solve, into a temporary folder: `pinned` (as every stage runs, core.floatpaths),
`native` (the pin off: the libraries' own choice on this CPU), a BLAS core type (`Nehalem`,
`Sandybridge`, ... forced through OPENBLAS_CORETYPE, pinned or `-native`), `cv2-unoptimized`
(OpenCV without its dispatched SIMD code), `cv2-1thread`. Prints, per setting against `pinned`,
whether the calibration JSON and undistorted PNG bytes are equal, the largest relative change of
a calibration float (and which), and the largest change of the IK joints; writes the table as
JSON to reports/bench/float_paths.json. Reads data/backgrounds (run `dvc repro backgrounds`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from bench.figures import write_figures

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = ("native", "Nehalem", "Sandybridge", "Haswell", "Nehalem-native", "cv2-unoptimized", "cv2-1thread")

# one setting, in a fresh process: argv = setting, out folder, ids...
CHILD = """
import sys
setting, out, ids = sys.argv[1], sys.argv[2], sys.argv[3:]
import pipeline  # pins the float path (unless VISUOMOTOR_NATIVE_FLOATS), before numpy and cv2 load
import cv2
from pathlib import Path
if setting == "cv2-unoptimized":
    cv2.setUseOptimized(False)
if setting == "cv2-1thread":
    cv2.setNumThreads(1)
import pipeline.calibrate as calibrate
calibrate.main(["--backgrounds", "data/backgrounds", "--out", str(Path(out) / "calibration"), *ids])
from datagen.ik import Robot
from datagen.ik.grasp import IKParams, solve_grid
from pipeline.params import backgrounds, ik, load_params, render
params = load_params(backgrounds.SECTION, render.SECTION, ik.SECTION)
solve_grid(Robot.from_params(params), IKParams.from_params(params)).to_pickle(Path(out) / "grid.pkl")
"""


def environment(setting: str) -> dict[str, str]:
    """The child's environment for a setting: this one's, without float-path switches, plus its own."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OPENBLAS", "OPENCV_CPU", "VISUOMOTOR_NATIVE"))}
    env["PYTHONPATH"] = str(ROOT)
    name = setting.removesuffix("-native")
    if setting.endswith("native"):
        env["VISUOMOTOR_NATIVE_FLOATS"] = "1"
    if name not in ("pinned", "native", "cv2-unoptimized", "cv2-1thread"):
        env["OPENBLAS_CORETYPE"] = name
    return env


def run_setting(setting: str, out: Path, ids: list[str]) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, setting, str(out), *ids],
        cwd=ROOT,
        env=environment(setting),
        capture_output=True,
        text=True,
    )
    if proc.returncode:
        raise SystemExit(f"float_paths: setting {setting} failed:\n{proc.stderr[-2000:]}")


def floats(obj: Any, key: str = "") -> Iterator[tuple[str, float]]:
    """(path, value) of every float in a JSON document."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from floats(v, f"{key}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from floats(v, f"{key}[{i}]")
    elif isinstance(obj, float):
        yield key, obj


def compare(base: Path, other: Path, ids: list[str]) -> dict[str, Any]:
    """What differs between two settings' outputs."""
    import numpy as np
    import pandas as pd

    row: dict[str, Any] = {"json_equal": True, "png_equal": True, "max_rel": 0.0, "where": ""}
    for bg in ids:
        a_path, b_path = base / "calibration" / f"{bg}.json", other / "calibration" / f"{bg}.json"
        row["json_equal"] &= a_path.read_bytes() == b_path.read_bytes()
        row["png_equal"] &= a_path.with_suffix(".png").read_bytes() == b_path.with_suffix(".png").read_bytes()
        a, b = dict(floats(json.loads(a_path.read_text()))), dict(floats(json.loads(b_path.read_text())))
        for k in a:
            rel = abs(a[k] - b[k]) / max(abs(a[k]), 1e-300)
            if rel > row["max_rel"]:
                row["max_rel"], row["where"] = rel, f"{bg}{k}"
    qa = np.stack(pd.read_pickle(base / "grid.pkl")["q"].map(np.asarray))
    qb = np.stack(pd.read_pickle(other / "grid.pkl")["q"].map(np.asarray))
    row["ik_max_abs_rad"] = float(np.abs(qa - qb).max())
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ids", nargs="+", default=["bg00", "bg13"])
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS))
    ap.add_argument("--json", type=Path, help="where to write the figures (default reports/bench/float_paths.json)")
    a = ap.parse_args()
    from tools.learning import cpu_name  # the CPU, named as the learning report names it

    with tempfile.TemporaryDirectory() as tmp:
        run_setting("pinned", Path(tmp) / "pinned", a.ids)
        rows = {}
        for s in a.settings:
            run_setting(s, Path(tmp) / s, a.ids)
            rows[s] = compare(Path(tmp) / "pinned", Path(tmp) / s, a.ids)
    print(f"against `pinned` (every stage's path) on {cpu_name()}: {', '.join(a.ids)} and the IK grid")
    print(f"{'setting':18} {'JSON':8} {'PNG':8} {'max rel. change':>16}  {'where':34} {'IK joints (rad)':>15}")
    for s, r in rows.items():
        print(
            f"{s:18} {'same' if r['json_equal'] else 'differs':8} {'same' if r['png_equal'] else 'differs':8} "
            f"{r['max_rel']:16.2e}  {r['where'][:34]:34} {r['ik_max_abs_rad']:15.2e}"
        )
    path = write_figures("float_paths", {"cpu": cpu_name(), "ids": a.ids, "settings": rows}, a.json)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
