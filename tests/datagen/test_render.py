"""Tests of the render stage (datagen/render/, pipeline/render.py) on fixture backgrounds:
a made-up camera ~0.5 m from the board looking down 45 deg and a plain drawn checkerboard."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from core import camera, renders
from core.blocks import COLOUR_RGB, COLOURS
from core.errors import InputError
from core.noise import block_noise
from datagen import render as ar_render
from datagen.render.geometry import block_transforms, local_vertices
from datagen.render.labels import hull_of
from datagen.render.specs import draw_appearance
from tests.fixtures.pipeline_repo import stage_args
from tests.fixtures.render import PARAMS, SEED, _project, fixture_camera, fixture_photo

W, H = ar_render.OUTPUT_SIZE

RENDER_ARGS = stage_args("render")  # the paths dvc.yaml passes (every background)


@pytest.fixture(scope="module")
def cfg() -> ar_render.RenderConfig:
    return ar_render.RenderConfig.from_params(PARAMS)


@pytest.fixture(scope="module")
def background(cfg):
    K, rvec, tvec = fixture_camera(cfg.board)
    return fixture_photo(cfg.board, K, rvec, tvec), ar_render.Calibration(K, rvec, tvec, (1920, 1080))


@pytest.fixture
def scene(cfg, background):
    """The process's renderer (renderers cannot coexist under pyrender's EGL) on the fixture."""
    photo, calib = background
    r = ar_render.shared_renderer(cfg, SEED)
    r.set_background(photo, calib.K, calib.rvec, calib.tvec)
    return r, photo, calib


def B(i, shape, colour, x, y, z=0):
    return ar_render.BlockSpec(i, shape, colour, x, y, z)


# A layout with every colour, a stack, neighbours and pyramids.
LAYOUT = (
    B(0, "cube", "red", 3, 3),
    B(1, "cube", "blue", 3, 3, 1),
    B(2, "prism", "yellow", 3, 3, 2),
    B(3, "cube", "green", 0, 0),
    B(4, "prism", "white", 7, 7),
    B(5, "cube", "gray", 4, 3),
    B(6, "cube", "magenta", 3, 4),
    B(7, "cube", "cyan", 7, 0),
    B(8, "cube", "white", 1, 6),
)


def test_scaled_intrinsics_follow_the_resize(cfg):
    K, rvec, tvec = fixture_camera(cfg.board)
    T = camera.board_to_camera(rvec, tvec)
    pts = cfg.board.cell_centre(*np.meshgrid(range(8), range(8), [0, 3])).reshape(-1, 3)
    uv_big = camera.project(K, T, pts)
    uv_cv = cv2.projectPoints(pts, rvec, tvec, K, None)[0].reshape(-1, 2)
    np.testing.assert_allclose(uv_big, uv_cv, atol=1e-6)
    Ks = camera.scale_intrinsics(K, (1920, 1080), (W, H))
    expect = (uv_big + 0.5) * [W / 1920, H / 1080] - 0.5  # cv2.resize's pixel-centre mapping
    np.testing.assert_allclose(camera.project(Ks, T, pts), expect, atol=1e-9)


def test_opengl_camera_sees_what_opencv_projects(scene, cfg):
    """pyrender's projection and view matrices put board points at OpenCV's pixel centres."""
    r, _, _ = scene
    cam = r.cam_node.camera
    P = cam.get_projection_matrix(W, H)
    V = np.linalg.inv(r.scene.get_pose(r.cam_node))
    pts = cfg.board.cell_centre(*np.meshgrid(range(8), range(8), [0, 5])).reshape(-1, 3)
    clip = (P @ V @ np.c_[pts, np.ones(len(pts))].T).T
    ndc = clip[:, :3] / clip[:, 3:4]
    win_x, win_y = (ndc[:, 0] + 1) / 2 * W, (ndc[:, 1] + 1) / 2 * H
    uv_gl = np.stack([win_x - 0.5, H - win_y - 0.5], axis=1)  # window -> OpenCV pixel centres
    np.testing.assert_allclose(uv_gl, camera.project(r.K, r.T, pts), atol=1e-6)
    assert np.all(ndc[:, 2] > -1) and np.all(ndc[:, 2] < 1)


def test_rendered_silhouette_matches_projected_hull(scene, cfg):
    """A lone clean block: its labelled pixels fill the projected convex hull of its corners."""
    r, _, _ = scene
    for shape in ("cube", "prism"):
        spec = ar_render.SampleSpec(f"lone_{shape}", 0, 0, (B(0, shape, "red", 2, 5),))
        out = r.render(spec, keep_labels=True)
        mask = out.labels == 0
        verts = local_vertices(shape, cfg.board.block_size) + cfg.board.cell_centre(2, 5, 0)
        hull = hull_of(camera.project(r.K, r.T, verts))
        m = cv2.moments(hull)
        hull_centroid = np.array([m["m10"], m["m01"]]) / m["m00"]
        rr, cc = np.nonzero(mask)
        np.testing.assert_allclose([cc.mean(), rr.mean()], hull_centroid, atol=0.35)
        assert abs(mask.sum() / m["m00"] - 1) < 0.05
        assert out.visible[0] > 0.95 and out.present == [True]
        x1, y1, x2, y2 = out.boxes[0]
        lo, hi = hull.min(0), hull.max(0)
        assert abs(x1 - lo[0]) < 1.0 and abs(x2 - hi[0]) < 1.0 and abs(y1 - lo[1]) < 1.0 and abs(y2 - hi[1]) < 1.0


@pytest.mark.parametrize("variant", [0, 1, 2, 3])
def test_boxes_inside_image_and_contain_projected_centres(scene, variant):
    r, _, _ = scene
    out = r.render(ar_render.SampleSpec(f"L1_bgX_v{variant}", variant, 2, LAYOUT), keep_labels=True)
    assert out.classes[2] == "pyramid_yellow" and out.block_ids == list(range(len(LAYOUT)))
    for i, (box, pres, vis) in enumerate(zip(out.boxes, out.present, out.visible)):
        assert pres == (box is not None) and 0.0 <= vis <= 1.0
        if not pres:
            continue
        x1, y1, x2, y2 = box
        assert 0 <= x1 < x2 <= W and 0 <= y1 < y2 <= H
        rr, cc = np.nonzero(out.labels == i)  # the box is the extent of the visible mask
        assert (x1, y1, x2, y2) == (cc.min(), rr.min(), cc.max() + 1, rr.max() + 1)
        if vis > 0.6:
            u, v = out.centres_uv[i]
            assert x1 <= u <= x2 and y1 <= v <= y2, (i, box, (u, v))
    assert sum(out.present) >= 8  # only the red cube under the stack may be hidden


def _chroma(bgr):
    rgb = np.asarray(bgr, float)[::-1]
    return rgb / max(rgb.mean(), 1e-6)


def test_mean_colour_of_each_block_matches_its_class(scene):
    r, _, _ = scene
    for k in range(3):  # clean and noisy, different lights
        out = r.render(ar_render.SampleSpec(f"L2_bgX_v{k}", k, 3, LAYOUT), keep_labels=True)
        img = cv2.imdecode(np.frombuffer(out.image, np.uint8), cv2.IMREAD_COLOR)
        brightness = {}
        for i, b in enumerate(LAYOUT):
            if out.visible[i] < 0.3:
                continue
            mask = cv2.erode((out.labels == i).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            mean = img[mask].mean(0)
            brightness[b.colour] = mean.mean()
            chromatic = [c for c in COLOURS if c not in ("white", "gray")]
            got = _chroma(mean)
            if b.colour in chromatic:
                # the palette is linear RGB; the image is gamma-encoded (pyrender: 1/2.2)
                ref = {c: _chroma(np.array(COLOUR_RGB[c])[::-1] ** (1 / 2.2)) for c in chromatic}
                nearest = min(chromatic, key=lambda c: np.linalg.norm(ref[c] - got))
                assert nearest == b.colour, (k, b, mean)
            else:
                assert np.ptp(got) < 0.25, (k, b, mean)  # achromatic
        # the target's box: its mean colour is pulled towards the block's hue
        x1, y1, x2, y2 = (int(v) for v in out.boxes[3])
        box_mean = img[y1:y2, x1:x2].reshape(-1, 3).mean(0)[::-1]
        assert np.argmax(box_mean) == 1  # green dominates the green cube's box
        assert brightness["white"] > brightness["gray"] * 1.3


def test_clean_and_noisy_differ_only_by_the_noise(scene, cfg):
    """Same layout and background, same light: the photo is untouched outside the blocks (and
    their shadows); the blocks move exactly by core.noise's draws."""
    r, _, _ = scene
    clean = ar_render.SampleSpec("L3_bgX_v0", 0, 0, LAYOUT)
    noisy = ar_render.SampleSpec("L3_bgX_v2", 2, 0, LAYOUT)
    app = draw_appearance(SEED, clean.sample_id, len(LAYOUT), cfg)
    app = ar_render.Appearance(**{**app.__dict__, "light_dir": np.array([0.0, 0.0, 1.0])})  # shadows below
    a = r.render(clean, app=app, keep_labels=True)
    b = r.render(noisy, app=app, keep_labels=True)
    assert (a.classes, a.block_ids, a.target_block_id) == (b.classes, b.block_ids, b.target_block_id)
    diff = np.abs(a.pixels.astype(int) - b.pixels.astype(int)).max(-1) > 0
    blocks = ((a.labels >= 0) | (b.labels >= 0)).astype(np.uint8)
    near = cv2.dilate(blocks, np.ones((27, 27), np.uint8)) > 0  # + shadow blur radius
    assert diff.any() and not (diff & ~near).any()
    # the noisy poses are the clean ones moved by the shared noise function
    nz = block_noise(SEED, noisy.sample_id, 2, len(LAYOUT), cfg.noise)
    t0 = block_transforms(cfg.board, LAYOUT, block_noise(SEED, clean.sample_id, 0, len(LAYOUT), cfg.noise))
    t2 = block_transforms(cfg.board, LAYOUT, nz)
    np.testing.assert_allclose(t2[:, :3, 3] - t0[:, :3, 3], nz.displacement, atol=1e-3)  # + centroid pivot
    cubes = [i for i, blk in enumerate(LAYOUT) if blk.shape == "cube"]
    np.testing.assert_allclose(t2[cubes, :3, 3] - t0[cubes, :3, 3], nz.displacement[cubes], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(t2[:, :3, :3], axis=1), nz.scale, atol=1e-12)
    assert a.boxes != b.boxes


def test_block_behind_a_stack_and_outside_the_view_are_flagged(cfg):
    K, rvec, tvec = fixture_camera(cfg.board, f=3600.0, aim=(-0.015, 0.05))  # in line with column 3
    r = ar_render.shared_renderer(cfg, SEED)
    r.set_background(fixture_photo(cfg.board, K, rvec, tvec), K, rvec, tvec)
    stack = tuple(B(i, "cube", "gray", 3, 5, i) for i in range(4))
    layout = stack + (B(4, "cube", "red", 3, 4), B(5, "cube", "blue", 0, 0), B(6, "cube", "green", 5, 5))
    for v in (0, 1):
        out = r.render(ar_render.SampleSpec(f"L4_bgX_v{v}", v, 4, layout), keep_labels=True)
        # behind the stack (clean pose: the noise may move it into view); off the zoomed view
        for i in (4, 5) if v == 0 else (5,):
            assert out.present[i] is False and out.boxes[i] is None and out.visible[i] == 0.0
            assert not (out.labels == i).any()
        assert out.present[6] and out.present[3] and out.visible[6] > 0.9


def test_rows_depend_only_on_seed_and_sample(scene, cfg):
    """Same sample on a fresh renderer, after other samples, in a pool of 2: same bytes."""
    r, photo, calib = scene
    specs = [ar_render.SampleSpec(f"L5_bgX_v{v}", v, 1, LAYOUT[: 3 + v]) for v in range(4)]
    first = [r.render(s).row() for s in specs]
    again = list(ar_render.render_samples(cfg, SEED, photo, calib, specs[::-1], workers=1))[::-1]
    pooled = list(ar_render.render_samples(cfg, SEED, photo, calib, specs, workers=2))
    assert first == again == pooled
    other = list(ar_render.render_samples(cfg, SEED + 1, photo, calib, specs[:1], workers=1))
    assert other[0]["image"] != first[0]["image"]


# ---------------------------------------------------------------------------------------------
# The stage on a fixture project
# ---------------------------------------------------------------------------------------------


def test_stage_subset_rows_equal_full_run_rows(tmp_path, monkeypatch, cfg):
    from pipeline import render

    full, sub = tmp_path / "full", tmp_path / "sub"
    _project(full, cfg, workers=2)
    _project(sub, cfg, workers=1)
    s = pd.read_parquet(sub / "data/etr/samples.parquet")
    s.iloc[:13].to_parquet(sub / "data/etr/samples.parquet")  # `subset: 13`
    monkeypatch.chdir(full)
    render.main(RENDER_ARGS)
    monkeypatch.chdir(sub)
    render.main(RENDER_ARGS)
    a = pq.read_table(full / "data/renders/bgA.parquet")
    assert a.schema.equals(renders.SCHEMA, check_metadata=False) and a.num_rows == 20
    assert a.column("sample_id").to_pylist() == [f"L{l:05d}_bgA_v{v}" for l in range(5) for v in range(4)]
    n_sub = 0
    whole_a = {r["sample_id"]: r for r in a.to_pylist()}
    for bg in ("bgA", "bgB"):
        whole = {r["sample_id"]: r for r in pq.read_table(full / f"data/renders/{bg}.parquet").to_pylist()}
        part = pq.read_table(sub / f"data/renders/{bg}.parquet").to_pylist()
        assert [r["sample_id"] for r in part] == [i for i in s.iloc[:13]["sample_id"] if bg in i]
        assert all(r == whole[r["sample_id"]] for r in part)  # byte-identical rows
        n_sub += len(part)
    assert n_sub == 13
    s[s.background_id == "bgA"].to_parquet(sub / "data/etr/samples.parquet")
    render.main([*RENDER_ARGS, "--background", "bgB"])
    assert pq.read_table(sub / "data/renders/bgB.parquet").num_rows == 0  # written, empty
    rows = pq.read_table(full / "data/renders/bgB.parquet").to_pylist()
    assert len(rows) == 20 and all(len(r["boxes"]) == len(r["block_ids"]) == len(r["present"]) for r in rows)
    img = cv2.imdecode(np.frombuffer(rows[0]["image"], np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (H, W, 3)
    assert not list((full / "data/renders").glob(".*tmp"))  # atomic: no temporaries left
    # the contact sheet: clean + noisy of a few backgrounds, rendered as the stage renders them
    monkeypatch.chdir(full)
    render.main([*RENDER_ARGS, "--sheet", "reports/renders.png"])
    sheet = cv2.imread(str(full / "reports/renders.png"))
    assert sheet.shape == (2 * H, 3 * W, 3)
    first = cv2.imdecode(np.frombuffer(whole_a["L00004_bgA_v0"]["image"], np.uint8), cv2.IMREAD_COLOR)
    corner = (slice(H - 60, H), slice(W - 200, W))  # no annotation there: the very same pixels
    assert np.array_equal(sheet[:H, :W][corner], first[corner])


def test_bad_inputs_name_file_item_and_reason(tmp_path, monkeypatch, cfg):
    from pipeline import render

    _project(tmp_path, cfg, workers=1)
    monkeypatch.chdir(tmp_path)
    lay = pd.read_parquet("data/etr/layouts.parquet")
    bad = lay.copy()
    bad.loc[3, "color"] = "purple"
    bad.to_parquet("data/etr/layouts.parquet")
    with pytest.raises(InputError, match=r"layouts.parquet: layout 0 block 3: unknown colour 'purple'"):
        render.main([*RENDER_ARGS, "--background", "bgA"])
    bad = lay.copy()
    bad.loc[0, "x"] = 8
    bad.to_parquet("data/etr/layouts.parquet")
    with pytest.raises(InputError, match=r"layout 0 block 0: cell \(8, .*outside"):
        render.main([*RENDER_ARGS, "--background", "bgA"])
    lay.to_parquet("data/etr/layouts.parquet")
    smp = pd.read_parquet("data/etr/samples.parquet")
    s2 = smp.copy()
    s2.loc[0, "target_block_id"] = 99
    s2.to_parquet("data/etr/samples.parquet")
    with pytest.raises(InputError, match=r"sample L00000_bgA_v0: target block 99"):
        render.main([*RENDER_ARGS, "--background", "bgA"])
    smp.to_parquet("data/etr/samples.parquet")
    c = json.loads(Path("data/calibration/bgB.json").read_text())
    c["image_size"] = [1280, 720]
    Path("data/calibration/bgB.json").write_text(json.dumps(c))
    with pytest.raises(
        InputError, match=r"bgB.json: image_size: \[1280, 720\] but the undistorted photo is 1920 x 1080"
    ):
        render.main([*RENDER_ARGS, "--background", "bgB"])
    Path("data/calibration/bgA.png").unlink()
    with pytest.raises(InputError, match=r"bgA.png: file: missing"):
        render.main([*RENDER_ARGS, "--background", "bgA"])
    assert not Path("data/renders/bgA.parquet").exists()
    with pytest.raises(InputError, match="not listed"):
        render.main([*RENDER_ARGS, "--background", "bg99"])


def test_region_readback_gives_the_same_rows_as_whole_frame(scene):
    """The fast path (scissored draw, read back only the blocks' region) changes no byte."""
    r, _, _ = scene
    specs = [ar_render.SampleSpec(f"L6_bgX_v{v}", v, 0, LAYOUT[v:]) for v in range(4)]
    fast = [r.render(s).row() for s in specs]
    r.full_frame = True
    try:
        slow = [r.render(s).row() for s in specs]
    finally:
        r.full_frame = False
    assert fast == slow
