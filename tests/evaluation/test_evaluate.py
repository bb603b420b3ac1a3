"""The `evaluate` stage and `model.predict` on fixture shards (written by pipeline.shards itself)
with a tiny untrained model: every metric computed, reports written, controls and degenerate
cases right. `build_fixture` is also used by tests/evaluation/test_report_browser.py."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import torch

from core import blocks, nico_arm
from core.board import Board
from core.errors import InputError
from evaluation.inference import Inference, run_inference
from evaluation.inputs import block_cells, check_sentences, read_layout_cells, read_split_meta
from evaluation.params import EvalParams
from evaluation.results import compute_results, json_safe
from model.checkpoint import load
from pipeline import evaluate
from tests.fixtures.cameras import look_at_calibration
from tests.fixtures.evaluate import (
    EVAL,
    IMG_H,
    IMG_W,
    LAYOUTS,
    board_params,
    build_fixture,
    run_stage,
    stage_params,
    tiny_model,
)
from tests.fixtures.project import eval_params
from tools import predict as predict_cli


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return build_fixture(tmp_path_factory.mktemp("evaluate"))


def test_metrics_json_has_every_figure(built):
    m = json.loads((built["reports"] / "metrics.json").read_text())
    for path in (
        "detection.map50",
        "visuomotor.mse",
        "reach.success_rate",
        "reach.wrong_object_rate",
        "reach.mean_distance_m",
        "controls.constant_mse",
        "controls.shuffled_sentence_mse",
        "bias.pearson_r",
        "bias.pearson_p",
    ):
        sec, key = path.split(".")
        assert key in m[sec], path
    assert m["samples"] == 10
    assert 0.0 <= m["detection"]["map50"] <= 1.0
    assert set(m["detection"]["per_class"]) == set(blocks.CLASS_NAMES)
    # visible validation instances: 10 samples, layout 2's bottom block hidden (2 val samples)
    assert m["detection"]["instances"] == sum(2 * len(b) for b in LAYOUTS.values()) - 2
    assert m["detection"]["per_class"]["cube_red"]["instances"] == 2 + 2  # layout 0 twice, layout 2's top-left twice
    # r is a number, or null with the reason written down
    assert (m["bias"]["pearson_r"] is None) == ("note" in m["bias"])
    assert set(m["visuomotor"]["mae_deg"]) == set(nico_arm.JOINT_NAMES)
    assert set(m["visuomotor"]["mse_by_blocks"]) == {"2", "3"}
    assert sum(v["samples"] for v in m["reach"]["by_same_class_blocks"].values()) == 10
    assert m["reach"]["radius_m"] == pytest.approx(board_params()["block_size"] / 2)
    # the fixture's grid joints are not IK solutions: the oracle check is computed, not assumed
    assert m["reach"]["oracle_mean_distance_m"] > 0
    kinds = m["reach"]["wrong_object_kinds"]
    assert set(kinds) == {"same_stack", "same_class", "other_class"}
    assert sum(kinds.values()) == pytest.approx(m["reach"]["wrong_object_rate"])
    assert m["context"]["checkpoint_step"] == 5


def test_constant_control_is_the_train_mean(built):
    m = json.loads((built["reports"] / "metrics.json").read_text())
    tr = pd.concat([pq.read_table(f).to_pandas() for f in sorted((built["shards"] / "train").glob("*.parquet"))])
    va = pd.concat([pq.read_table(f).to_pandas() for f in sorted((built["shards"] / "val").glob("*.parquet"))])
    mean = np.stack(tr["joints_norm"].map(np.asarray)).mean(0)
    true = np.stack(va["joints_norm"].map(np.asarray))
    assert m["controls"]["constant_mse"] == pytest.approx(float(((true - mean) ** 2).mean()), rel=1e-6)
    preds = pd.read_csv(built["reports"] / "evaluate" / "predictions.csv")
    assert len(preds) == 10 and (preds["sentence"] != preds["shuffled_sentence"]).all()
    assert m["visuomotor"]["mse"] == pytest.approx(preds["sq_error"].mean(), rel=1e-5)
    assert m["controls"]["shuffled_sentence_mse"] == pytest.approx(preds["sq_error_shuffled"].mean(), rel=1e-5)


def test_reports_written(built):
    rep = built["reports"]
    for name in (
        "per_class",
        "per_cell",
        "per_joint",
        "mse_by_blocks",
        "reach_by_same_class",
        "predictions",
        "per_background",
    ):
        assert (rep / "evaluate" / f"{name}.csv").stat().st_size > 0
    cells = pd.read_csv(rep / "evaluate" / "per_cell.csv")
    assert len(cells) == 64 and cells["instances"].sum() == 24
    assert (
        cells.loc[(cells.x == 6) & (cells.y == 6), "instances"].item() == 2
    )  # only the top block of (6, 6) is visible
    figs = sorted(p.name for p in (rep / "evaluate" / "figures").glob("*.png"))
    assert figs == sorted(
        [
            "per_class_ap.png",
            "pr_curves.png",
            "cell_heatmaps.png",
            "bias_scatter.png",
            "mse.png",
            "joint_errors.png",
            "reach.png",
            "examples.png",
        ]
    )
    for f in figs:
        img = cv2.imread(str(rep / "evaluate" / "figures" / f))
        assert img is not None and img.shape[0] > 200 and img.std() > 5
    page = (rep / "index.html").read_text()
    assert page.count("data:image/png;base64,") == len(figs)
    assert 'src="http' not in page and 'href="http' not in page  # self-contained
    assert "0.9130" in page and "-0.3263" in page  # the paper's figures beside ours


def test_per_background_and_training_rows(built, tmp_path):
    """evaluate.max_samples takes the first validation rows; train_samples adds the training rows'
    figures beside them, per background too."""
    params = stage_params()
    params["evaluate"] = {**EVAL, "max_samples": 6, "train_samples": 4}
    m = run_stage(built, params, tmp_path)
    assert m["samples"] == 6 and m["evaluated"] == {"val_samples": 6, "val_samples_in_split": 10, "train_samples": 4}
    assert m["train_split"]["samples"] == 4 and m["val_split"]["mse"] == m["visuomotor"]["mse"]
    pb = pd.read_csv(tmp_path / "evaluate" / "per_background.csv")
    assert set(pb["split"]) == {"val", "train"} and pb.groupby("split")["samples"].sum().to_dict() == {
        "train": 4,
        "val": 6,
    }
    preds = pd.read_csv(tmp_path / "evaluate" / "predictions.csv")
    assert preds["sample_id"].tolist() == read_split_meta(built["shards"], "val")["sample_id"].tolist()[:6]
    val = pb[pb["split"] == "val"].iloc[0]
    assert val["mse"] == pytest.approx(preds["sq_error"].mean(), rel=1e-6)
    assert "Fitting and generalising" in (tmp_path / "index.html").read_text()


def test_one_training_row_is_refused_in_one_line(built, tmp_path):
    """The training rows go through the validation rows' code: fewer than 2 have no derangement."""
    params = stage_params()
    params["evaluate"] = {**EVAL, "train_samples": 1}
    with pytest.raises(InputError, match=r"train: samples: 1 sample\(s\): the shuffled-sentence control needs >= 2"):
        run_stage(built, params, tmp_path)


def test_command_line_names_every_folder(monkeypatch, capsys):
    """No folder has a default: each is a required option, passed to run() in its order."""
    calls = []
    monkeypatch.setattr(evaluate, "load_params", lambda *sections: {"sections": sections})
    monkeypatch.setattr(evaluate, "run", lambda params, *folders: calls.append(folders))
    with pytest.raises(SystemExit) as e:
        evaluate.main(["--shards", "s", "--models", "m"])
    assert e.value.code == 2 and "--etr" in capsys.readouterr().err
    argv = "--shards s --models m --etr e --ik i --calibration c --reports r".split()
    evaluate.main(argv)
    assert calls == [tuple(Path(name) for name in "smeicr")]


def test_refuses_a_model_of_another_joint_normalisation(built, tmp_path):
    models = tiny_model(tmp_path / "models", built["shards"], normalisation=None)
    with pytest.raises(InputError, match="normalised"):
        run_stage(built, stage_params(), tmp_path / "r", models=models)


def test_shuffled_path_equals_forward(built):
    """The alt-sentence path (image features reused) gives the model's own joints for the same sentences."""
    from model.batch import collate
    from model.data import ShardDataset

    model = load(built["models"])
    ds = ShardDataset(built["shards"], "val", input_size=model.config.input_size, tokenizer=model.tokenizer)
    meta = read_split_meta(built["shards"], "val")
    settings = eval_params(batch_size=4, device="cpu", max_samples=0, train_samples=0)
    inf = run_inference(
        model,
        ds,
        collate,
        meta["sentence"].tolist(),
        meta["sample_id"].tolist(),
        settings,
        torch.device("cpu"),
        progress=False,
    )
    np.testing.assert_allclose(inf.joints_shuffled, inf.joints, atol=1e-6)
    assert inf.sample_ids == meta["sample_id"].tolist()


def test_perfect_predictions(built):
    """Detections = ground truth and joints = labels: mAP 1, MSE 0, every reach as the oracle's;
    the per-cell mAP is constant, so Pearson r is undefined and says why."""
    from model.data import ShardDataset

    ds = ShardDataset(built["shards"], "val", input_size=(248, 136))
    items = list(ds)
    meta = read_split_meta(built["shards"], "val")
    cells = block_cells(meta, read_layout_cells(built["etr"] / "layouts.parquet"), "layouts")
    true = np.stack(meta["joints_norm"].map(np.asarray)).astype(float)
    gts = [{"boxes": it["boxes"].numpy(), "labels": it["labels"].numpy()} for it in items]
    dets = [{"boxes": g["boxes"], "scores": np.linspace(0.9, 0.5, len(g["boxes"])), "labels": g["labels"]} for g in gts]
    inf = Inference(meta["sample_id"].tolist(), dets, gts, true, true)
    board = Board.from_params(board_params())
    tc = np.stack(meta["target_cell"].map(np.asarray))
    targets = board.cell_centre(tc[:, 0], tc[:, 1], tc[:, 2])
    lo, hi = ds.joint_lower.astype(float), ds.joint_upper.astype(float)

    def fake_fk(q):  # an arm that always reaches the labelled cell exactly
        return targets.copy()

    res = compute_results(
        inf,
        meta,
        cells,
        ds.class_names,
        ds.joint_names,
        lo,
        hi,
        true.mean(0),
        board,
        fake_fk,
        targets,
        meta["sentence"].tolist()[::-1],
        0.5,
        {},
    )
    m = res.metrics
    assert m["detection"]["map50"] == 1.0
    assert m["visuomotor"]["mse"] == 0.0 and m["controls"]["shuffled_sentence_mse"] == 0.0
    assert m["reach"]["success_rate"] == 1.0 and m["reach"]["wrong_object_rate"] == 0.0
    assert set(m["reach"]["wrong_object_kinds"].values()) == {0.0}
    assert set(res.tables["predictions"]["wrong_object_kind"]) == {""}
    assert m["bias"]["pearson_r"] is None and "constant" in m["bias"]["note"]
    safe = json_safe(m)
    json.dumps(safe, allow_nan=False)


def test_bad_inputs(built, tmp_path):
    with pytest.raises(InputError, match="evaluate.device: 'gpu'"):  # the rest: tests/core/test_params.py
        EvalParams.from_params({"evaluate": {**EVAL, "device": "gpu"}})
    with pytest.raises(InputError, match="sample 'a' sentence"):
        check_sentences(["one two three four"], ["a"], 3, Path("val"))
    lay = pd.read_parquet(built["etr"] / "layouts.parquet")
    lay[lay["layout_id"] != 4].to_parquet(tmp_path / "layouts.parquet", index=False)
    meta = read_split_meta(built["shards"], "val")
    with pytest.raises(InputError, match="layout 4 block"):
        block_cells(meta, read_layout_cells(tmp_path / "layouts.parquet"), tmp_path / "layouts.parquet")
    with pytest.raises(InputError, match="missing"):
        read_layout_cells(tmp_path / "nope.parquet")


def test_predict_cli(built, tmp_path, capsys):
    from model import predict

    rows = pq.read_table(sorted((built["shards"] / "val").glob("*.parquet"))[0]).to_pylist()
    img_path = tmp_path / "scene.jpg"
    img_path.write_bytes(rows[0]["image"])
    out = tmp_path / "pred.png"
    assert (
        predict_cli.main(
            [
                "--checkpoint",
                str(built["models"]),
                "--image",
                str(img_path),
                "--text",
                rows[0]["sentence"],
                "--out",
                str(out),
                "--score",
                "0.0",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    for name in nico_arm.JOINT_NAMES:
        assert name in text
    assert text.count(" rad ") == 6 and text.count(" deg ") == 6 and "detections (" in text
    pic = cv2.imread(str(out))
    assert pic is not None and pic.shape[:2] == (IMG_H, IMG_W)
    # the same through the function, with a calibration: a grasp point in the image's pixels
    model = load(built["models"])
    calib = json.loads((built["calibration"] / "bg12.json").read_text())
    board = Board.from_params(board_params())
    from datagen.ik import Robot

    p = predict.predict(model, predict.load_image(img_path), rows[0]["sentence"], 0.0, calib, Robot(board).fk_board)
    assert p.joints_rad.shape == (6,) and np.all(p.joints_rad >= np.array(nico_arm.JOINT_LOWER) - 1e-9)
    assert p.grasp_px.shape == (2,) and p.target is not None and "grasp point" in p.target_reason
    # the boxes come back in the pixels of the image passed in (990 x 540), not the model's input
    assert p.boxes.size == 0 or p.boxes[:, 2].max() > 248
    assert (
        predict_cli.main(
            ["--checkpoint", str(built["models"]), "--image", str(tmp_path / "missing.jpg"), "--text", "x"]
        )
        == 2
    )


def test_projection_follows_the_resize():
    """predict's projection: OpenCV's pinhole projection in the calibrated photo, then the pixel
    mapping of cv2.resize, u' = (u + 0.5) * s - 0.5 (core.camera.scale_intrinsics)."""
    from model.predict import project_board_points

    board = Board.from_params(board_params())
    c = look_at_calibration(board)
    pts = board.cell_centre(np.array([0, 3, 7]), np.array([0, 5, 7]), np.array([0, 1, 4]))
    full = cv2.projectPoints(pts, np.asarray(c["rvec"]), np.asarray(c["tvec"]), np.asarray(c["K"]), np.zeros(5))[0][
        :, 0
    ]
    np.testing.assert_allclose(project_board_points(c, pts, (1920, 1080)), full, atol=1e-6)
    s = np.array([990 / 1920, 540 / 1080])
    np.testing.assert_allclose(project_board_points(c, pts, (990, 540)), (full + 0.5) * s - 0.5, atol=1e-6)


def test_named_class():
    from model.predict import named_class

    assert named_class("take the purple one on top of the blue block", blocks.CLASS_NAMES) == ("magenta", "cube")
    assert named_class("Pick up the turquoise pyramid", blocks.CLASS_NAMES) == ("cyan", "pyramid")
    assert named_class("grab it", blocks.CLASS_NAMES) == (None, None)
