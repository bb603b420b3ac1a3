"""Same seed, same bytes: two runs of a stage on the same inputs write identical files.

The cause of the differences once seen (7 of 15 photos, 2-62 pixels): pyrender keeps a scene's
nodes in sets ordered by memory address, and both the draw order of meshes at equal distance and
the order of the lights in the shader's sum followed it (datagen/backgrounds/ OrderedScene). The
stage runs here are separate processes, so memory addresses differ between them as between two
users' runs. The end-to-end check (a fresh clone's `dvc repro shards` on the CI subset against the session's
CI-subset copy) is marked slow, like the other DVC end-to-end tests."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pipeline.params.all_sections import load_all_params

REPO = Path(__file__).resolve().parents[2]
PARAMS = load_all_params(REPO / "params.yaml")


def tree_hashes(root: Path, *folders: str) -> dict[str, str]:
    """SHA-256 of every file under root/<folder>, by path relative to root."""
    out = {}
    for folder in folders:
        for p in sorted((root / folder).rglob("*")):
            if p.is_file():
                out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _stage(cwd: Path, stage: str) -> None:
    """`python -m pipeline.<stage>` with dvc.yaml's arguments (a foreach stage: every id)."""
    from tests.fixtures.pipeline_repo import env, stage_args

    args = ["-m", f"pipeline.{stage}", *stage_args(stage)]
    proc = subprocess.run([sys.executable, *args], cwd=cwd, env=env(), capture_output=True, text=True)
    assert proc.returncode == 0, f"{' '.join(args)} failed:\n{proc.stderr[-4000:]}"


def test_ordered_scene_draws_and_lights_in_insertion_order():
    import pyrender
    import trimesh

    from datagen.backgrounds import OrderedScene

    scene = OrderedScene(ambient_light=[0.1, 0.1, 0.1])
    box = pyrender.Mesh.from_trimesh(trimesh.creation.box((0.1, 0.1, 0.1)))
    meshes = [scene.add(box, name=f"m{i}") for i in range(40)]  # all at the origin: a tie
    far = scene.add(box, pose=_at(0, 0, -5))
    lights = [
        scene.add(pyrender.PointLight(intensity=1.0)),
        scene.add(pyrender.SpotLight(intensity=1.0)),
        scene.add(pyrender.DirectionalLight(intensity=1.0)),
        scene.add(pyrender.PointLight(intensity=2.0)),
    ]
    scene.add(pyrender.PerspectiveCamera(yfov=1.0), pose=_at(0, 0, 2))
    scene.remove_node(meshes[7])
    expected = meshes[:7] + meshes[8:]
    assert list(scene.mesh_nodes) == expected + [far]
    # pyrender's renderer: farthest first, ties in insertion order
    assert pyrender.Renderer._sorted_mesh_nodes(None, scene) == [far] + expected
    assert list(scene.light_nodes) == [lights[0], lights[3], lights[1], lights[2]]  # point, spot, directional
    assert len(scene.nodes) == 39 + 1 + 4 + 1 and meshes[7] not in scene.nodes


def _at(x: float, y: float, z: float):
    import numpy as np

    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def test_backgrounds_rerun_writes_identical_bytes(tmp_path):
    """Two runs of the stage (separate processes) on two photos and one calibration view."""
    params = PARAMS | {
        "backgrounds": PARAMS["backgrounds"]
        | {"ids": ["bg09", "bg10"], "val": [], "distractors": ["bg10"], "calibration_views": 1}
    }
    hashes = []
    for run in ("a", "b"):
        root = tmp_path / run
        root.mkdir()
        (root / "params.yaml").write_text(yaml.safe_dump(params))
        _stage(root, "backgrounds")
        hashes.append(tree_hashes(root, "data/backgrounds"))
    assert len(hashes[0]) >= 7  # 2 photos + truth, 1 view + truth, views.json, manifest, sources
    assert hashes[0] == hashes[1]


def test_render_rerun_writes_identical_bytes(tmp_path):
    """Two runs of `render` (separate processes, two workers each) on the same inputs."""
    from datagen import render as ar_render
    from tests.fixtures.render import _project

    cfg = ar_render.RenderConfig.from_params(PARAMS)
    hashes = []
    for run in ("a", "b"):
        root = tmp_path / run
        root.mkdir()
        _project(root, cfg, n_layouts=3, workers=2)
        _stage(root, "render")
        hashes.append(tree_hashes(root, "data/renders"))
    assert sorted(hashes[0]) == ["data/renders/bgA.parquet", "data/renders/bgB.parquet"]
    assert hashes[0] == hashes[1]


@pytest.mark.slow
def test_a_fresh_clone_repros_the_ci_subset_identically(tmp_path, ci_subset):
    """A fresh copy of the project with its own DVC cache, `dvc repro shards` on the CI subset,
    against the session's CI-subset copy (tests/conftest.py, its own process and cache): every
    file under data/backgrounds, data/renders and data/shards is identical."""
    from tests.fixtures.pipeline_repo import dvc, make_repo, run

    root = make_repo(tmp_path / "clone")
    params = yaml.safe_load((root / "params.yaml").read_text())
    params["subset"] = 50
    params["render"]["workers"] = 1  # the data stages' params as the CI subset sets them (QUICK)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    run(root, "git", "commit", "-qam", "the CI subset")
    dvc(root, "repro", "shards")
    hashes = [tree_hashes(r, "data/backgrounds", "data/renders", "data/shards") for r in (ci_subset, root)]
    assert any(k.startswith("data/shards/") for k in hashes[0]) and len(hashes[0]) > 30
    different = sorted(k for k in hashes[0].keys() | hashes[1].keys() if hashes[0].get(k) != hashes[1].get(k))
    assert not different, f"{len(different)} files differ between the copies: {different[:10]}"
