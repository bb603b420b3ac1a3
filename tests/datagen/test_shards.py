"""The `shards` stage on small fixture inputs: joins, exclusions, schema, manifest, determinism."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from core import blocks, nico_arm
from core.errors import InputError
from core.shards import METADATA_KEY
from datagen.shards.config import params_hash
from tests.fixtures.project import NOISE
from tests.fixtures.shards import (
    BGS,
    IMG_H,
    IMG_W,
    VAL,
    _box_of,
    _layouts,
    fixture_params,
    make_inputs,
    read_split,
    run_stage,
)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Path], dict[str, Any]]:
    dirs = make_inputs(tmp_path_factory.mktemp("shards"))
    return dirs, run_stage(dirs, fixture_params())


def test_split_counts_and_exclusions(built: tuple[dict[str, Path], dict[str, Any]]) -> None:
    dirs, man = built
    samples = pd.read_parquet(dirs["etr"] / "samples.parquet")
    excluded = {e["sample_id"]: e["reason"] for e in man["excluded"]}
    # Layout 5 targets the unreachable cell in all its 6 samples; one sample's target is hidden.
    assert sum("unreachable" in r for r in excluded.values()) == 6
    assert all("(7, 0, 0)" in r for sid, r in excluded.items() if sid.startswith("L5_"))
    assert "not visible" in excluded["L3_bg00_v1"]
    assert len(excluded) == 7
    kept = samples[~samples["sample_id"].isin(excluded)]
    for split in ("train", "val"):
        df = read_split(dirs["out"], split)
        assert man["splits"][split] == len(df) == int((kept["split"] == split).sum())
        assert set(df["sample_id"]) == set(kept[kept["split"] == split]["sample_id"])
        assert set(df["background_id"]) <= (set(VAL) if split == "val" else set(BGS) - set(VAL))
    assert sum(man["per_variant"]["train"].values()) == man["splits"]["train"]
    assert sum(man["per_cell"]["val"].values()) == man["splits"]["val"]
    assert sum(man["per_class"]["train"].values()) == man["splits"]["train"]
    # Files: rows per file and row-group size from params.
    for split in ("train", "val"):
        for e in man["files"][split]:
            md = pq.ParquetFile(dirs["out"] / split / e["name"]).metadata
            assert md.num_rows == e["rows"] <= 10
            assert all(md.row_group(i).num_rows <= 4 for i in range(md.num_row_groups))
    assert [e["rows"] for e in man["files"]["train"]] == [10, 9]  # 24 train - 4 unreachable - 1 hidden


def test_joints_normalised_by_the_training_splits_min_max(built: tuple[dict[str, Path], dict[str, Any]]) -> None:
    """The original code's normalisation: min/max of the training labels in the metadata, the
    training rows spanning exactly [0, 1]; validation rows use the same range."""
    dirs, man = built
    train, val = read_split(dirs["out"], "train"), read_split(dirs["out"], "val")
    q = np.stack(train["joints"].map(np.asarray)).astype(float)
    lo = q.min(0)
    flat = q.max(0) - lo < 1e-6  # a joint that never moves keeps a 1 rad range (no division by 0)
    assert flat.any() and not flat.all()  # the fixture has both kinds
    hi = np.where(flat, lo + 1.0, q.max(0))
    for split in ("train", "val"):
        for f in sorted((dirs["out"] / split).glob("*.parquet")):
            md = json.loads(pq.read_schema(f).metadata[METADATA_KEY])
            assert md["joint_normalisation"] == "train_minmax"
            np.testing.assert_allclose(md["joint_min"], lo, atol=1e-6)
            np.testing.assert_allclose(md["joint_max"], hi, atol=1e-6)
            assert md["joint_lower"] == list(nico_arm.JOINT_LOWER)  # the limits stay beside them
            assert set(md["cameras"]) == set(train["background_id"]) | set(val["background_id"])
    qn = np.stack(train["joints_norm"].map(np.asarray))
    np.testing.assert_allclose(qn.min(0), 0.0, atol=1e-6)
    np.testing.assert_allclose(qn.max(0)[~flat], 1.0, atol=1e-6)
    assert man["joints"]["normalisation"] == "train_minmax"
    vq = np.stack(val["joints"].map(np.asarray)).astype(float)
    np.testing.assert_allclose(np.stack(val["joints_norm"].map(np.asarray)), (vq - lo) / (hi - lo), atol=1e-5)


def test_cameras_in_the_metadata_project_like_the_renderer(built: tuple[dict[str, Path], dict[str, Any]]) -> None:
    """Each background's camera: K scaled to the stored image size, R and t from rvec/tvec."""
    from core.camera import scale_intrinsics

    dirs, _ = built
    md = json.loads(pq.read_schema(sorted((dirs["out"] / "train").glob("*.parquet"))[0]).metadata[METADATA_KEY])
    for bg, cam in md["cameras"].items():
        c = json.loads((dirs["calibration"] / f"{bg}.json").read_text())
        np.testing.assert_allclose(cam["K"], scale_intrinsics(np.asarray(c["K"]), c["image_size"], md["image_size"]))
        np.testing.assert_allclose(cam["R"], cv2.Rodrigues(np.asarray(c["rvec"]))[0], atol=1e-12)
        np.testing.assert_allclose(cam["t"], c["tvec"])


def test_missing_calibration_names_the_file(tmp_path: Path) -> None:
    dirs = make_inputs(tmp_path)
    (dirs["calibration"] / f"{BGS[0]}.json").unlink()
    with pytest.raises(InputError, match=f"{BGS[0]}.json"):
        run_stage(dirs, fixture_params())


def test_row_contents_match_inputs(built: tuple[dict[str, Path], dict[str, Any]]) -> None:
    dirs, _ = built
    df = read_split(dirs["out"], "train").set_index("sample_id")
    lay = _layouts().set_index(["layout_id", "block_id"])
    grid = pd.read_parquet(dirs["ik"] / "grid.parquet")
    grid = grid[grid["step"] == "D"].set_index(["x", "y", "z"])
    renders = pd.concat([pd.read_parquet(dirs["renders"] / f"{bg}.parquet") for bg in BGS]).set_index("sample_id")
    md = json.loads(pq.read_schema(sorted((dirs["out"] / "train").glob("*.parquet"))[0]).metadata[METADATA_KEY])
    lo, hi = np.asarray(md["joint_min"]), np.asarray(md["joint_max"])
    for sid, r in df.iterrows():
        b = lay.loc[(r.layout_id, r.target_block_id)]
        cell = (int(b["x"]), int(b["y"]), int(b["z"]))
        assert r.target_class == blocks.class_name(b["shape"], b["color"])
        assert tuple(r.target_cell) == cell
        g = grid.loc[cell]
        np.testing.assert_allclose(r.joints, g.q, atol=1e-6)
        np.testing.assert_allclose(r.joints_norm, (np.asarray(r.joints, float) - lo) / (hi - lo), atol=1e-5)
        np.testing.assert_allclose(r.target_box, _box_of(*cell))
        src = renders.loc[sid]
        assert r.image == src.image  # JPEG bytes passed through untouched
        assert list(r.classes) == list(src.classes) and list(r.block_ids) == list(src.block_ids)
        # every block's cell in its layout, in block_ids order (the level head's labels)
        want = [tuple(int(lay.loc[(r.layout_id, k)][c]) for c in "xyz") for k in r.block_ids]
        assert [tuple(c) for c in r.cells] == want
        hidden = [i for i, p in enumerate(r.present) if not p]
        assert all(r.boxes[i] is None for i in hidden)
        assert hidden == ([0] if r.layout_id == 3 else [])


def test_schema_metadata(built: tuple[dict[str, Path], dict[str, Any]]) -> None:
    dirs, man = built
    f = dirs["out"] / "val" / man["files"]["val"][0]["name"]
    md = json.loads(pq.read_schema(f).metadata[METADATA_KEY])
    assert md["class_names"] == list(blocks.CLASS_NAMES)
    assert md["joint_names"] == list(nico_arm.JOINT_NAMES)
    assert md["joint_lower"] == list(nico_arm.JOINT_LOWER) and md["joint_upper"] == list(nico_arm.JOINT_UPPER)
    assert md["image_size"] == [IMG_W, IMG_H]
    assert md["params_hash"] == params_hash(fixture_params()) == man["params_hash"]
    assert md["split"] == "val"
    assert params_hash(fixture_params(row_group_size=5)) != md["params_hash"]


def test_deterministic_and_order(built: tuple[dict[str, Path], dict[str, Any]], tmp_path: Path) -> None:
    dirs, man = built
    again = dict(dirs, out=tmp_path / "again")
    man2 = run_stage(again, fixture_params())
    assert man2 == man  # includes every file's SHA-256
    plain = dict(dirs, out=tmp_path / "plain")
    run_stage(plain, fixture_params(shuffle=False))
    canon = pd.read_parquet(dirs["etr"] / "samples.parquet")["sample_id"].tolist()
    ids = read_split(plain["out"], "train")["sample_id"].tolist()
    assert ids == [s for s in canon if s in set(ids)]  # canonical order when not shuffled
    assert read_split(dirs["out"], "train")["sample_id"].tolist() != ids


@pytest.mark.parametrize("flag_style", ["flag", "both"])
def test_present_flag_styles(tmp_path: Path, flag_style: str) -> None:
    dirs = make_inputs(tmp_path, variants=1, flag_style=flag_style, hidden_target="L3_bg01_v0", step_kind="numbers")
    man = run_stage(dirs, fixture_params())
    assert any(e["sample_id"] == "L3_bg01_v0" and "not visible" in e["reason"] for e in man["excluded"])
    df = read_split(dirs["out"], "train")
    l3 = df[df["layout_id"] == 3]
    assert len(l3) and all(r.boxes[0] is None and not r.present[0] for r in l3.itertuples())


def _rewrite(path: Path, fn) -> None:
    t = pq.read_table(path).to_pylist()
    fn(t)
    pq.write_table(pa.Table.from_pylist(t), path)


def test_bad_inputs_name_file_and_item(tmp_path: Path) -> None:
    dirs = make_inputs(tmp_path, variants=1)
    bg0 = dirs["renders"] / "bg00.parquet"
    original = bg0.read_bytes()

    def expect(fn, *words: str) -> None:
        _rewrite(bg0, fn)
        with pytest.raises(InputError) as e:
            run_stage(dirs, fixture_params())
        msg = str(e.value)
        assert "bg00.parquet" in msg, msg
        for w in words:
            assert w in msg, msg
        bg0.write_bytes(original)

    def zero_visible(t):  # a box but visible 0 and no flag: the box would be invented
        t[0]["visible"][0] = 0.0

    def wrong_class(t):
        t[0]["classes"][0] = "cube_purple"

    def outside(t):
        t[0]["boxes"][0] = [900.0, 10.0, 1200.0, 40.0]

    def missing_sample(t):
        del t[0]

    def bad_jpeg(t):
        t[0]["image"] = b"not a jpeg"

    def wrong_target(t):
        t[0]["target_block_id"] = 99

    def ragged(t):
        t[0]["visible"] = t[0]["visible"][:-1]

    expect(zero_visible, "visible fraction 0")
    expect(wrong_class, "cube_purple")
    expect(outside, "outside")
    expect(missing_sample, "not rendered")
    expect(bad_jpeg, "JPEG")
    expect(wrong_target, "target_block_id")
    expect(ragged, "lengths")
    assert not dirs["out"].exists()  # nothing half-written


def test_missing_render_file_and_grid_errors(tmp_path: Path) -> None:
    dirs = make_inputs(tmp_path, variants=1)
    (dirs["renders"] / "bg01.parquet").rename(dirs["renders"] / "x.parquet")
    with pytest.raises(InputError, match="bg01.parquet: file: missing"):
        run_stage(dirs, fixture_params())
    (dirs["renders"] / "x.parquet").rename(dirs["renders"] / "bg01.parquet")
    grid = pd.read_parquet(dirs["ik"] / "grid.parquet")
    grid.at[int(grid.index[grid["step"] == "D"][0]), "q_norm"] = [0.0] * 6  # no longer (q - lower) / (upper - lower)
    grid.to_parquet(dirs["ik"] / "grid.parquet", index=False)
    with pytest.raises(InputError, match="grid.parquet: cell .* q_norm"):
        run_stage(dirs, fixture_params())
    grid = grid[grid["step"] != "D"]
    grid.to_parquet(dirs["ik"] / "grid.parquet", index=False)
    with pytest.raises(InputError, match="final 'D'"):
        run_stage(dirs, fixture_params())


def test_actual_labels_and_min_visible(tmp_path: Path) -> None:
    dirs = make_inputs(tmp_path, variants=1)
    samples = pd.read_parquet(dirs["etr"] / "samples.parquet")
    lo, hi = np.array(nico_arm.JOINT_LOWER), np.array(nico_arm.JOINT_UPPER)
    rows = []
    for i, sid in enumerate(samples["sample_id"]):
        for step in range(4):
            qn = np.full(6, (i % 10) / 10 + 0.05)
            rows.append(
                dict(
                    sample_id=sid,
                    step=step,
                    q=(lo + qn * (hi - lo)).tolist(),
                    q_norm=qn.tolist(),
                    error_m=0.0002 if i else 0.01,
                    reachable=i != 0,
                )
            )
    pd.DataFrame(rows).to_parquet(dirs["ik"] / "actual.parquet", index=False)
    params = fixture_params(min_target_visible=0.55)
    params["ik"]["target"] = "actual"
    params["render"] = {"noise": dataclasses.asdict(NOISE)}  # what the renders were drawn with
    # labels solved for other noise than the renders were drawn with are refused
    solved = dataclasses.asdict(NOISE)
    (dirs["ik"] / "summary.json").write_text(json.dumps({"actual": {"noise": {**solved, "scale": 0.2}}}))
    with pytest.raises(InputError, match="render.noise"):
        run_stage(dirs, params)
    (dirs["ik"] / "summary.json").write_text(json.dumps({"actual": {"noise": solved}}))
    man = run_stage(dirs, params)
    reasons = {e["sample_id"]: e["reason"] for e in man["excluded"]}
    first = samples["sample_id"].iloc[0]
    # Fixture targets have visible 0.5 + 0.1 * block_id: block 0 targets fall below 0.55.
    assert all(
        ("< shards.min_target_visible" in r) or ("unreachable" in r and s == first) or "not visible" in r
        for s, r in reasons.items()
    )
    kept = pd.concat([read_split(dirs["out"], s) for s in ("train", "val")])
    assert (kept["target_block_id"] > 0).all() and first not in set(kept["sample_id"])
    # The unreachable grid cell does not matter with actual labels.
    assert not any("unreachable" in r for s, r in reasons.items() if s.startswith("L5_"))
    params["ik"]["target"] = "nearest"
    with pytest.raises(InputError, match="ik.target"):
        run_stage(dirs, params)
