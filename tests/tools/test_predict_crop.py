"""tools.predict's path for a model that sees board crops: a full 990 x 540 image with its
calibration gives the joints and boxes of the pipeline's own crop path (the shard loader)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from core.crop import board_crop
from model.batch import collate
from model.data import ShardDataset, decode_image
from model.network import build_model
from model.predict import predict, scaled_camera
from model.vocab import Tokenizer
from tests.fixtures.evaluate import make_inputs
from tests.fixtures.project import tiny_config


@pytest.mark.parametrize("outline", [False, True])
def test_predict_on_the_full_image_gives_the_joints_of_the_pipelines_crop_path(tmp_path: Path, outline: bool) -> None:
    import pyarrow.parquet as pq

    from core.shards import shard_files

    dirs = make_inputs(tmp_path)
    shard_dir = dirs["shards"]
    rows = pq.read_table(shard_files(shard_dir, "val")[0], columns=["sentence", "image", "background_id"])
    tok = Tokenizer.build(rows.column("sentence").to_pylist())
    cfg = tiny_config(
        input_size=(192, 112),
        vocab_size=len(tok),
        fusion="grounded",
        reach="cell",
        camera=True,
        crop=True,
        crop_outline=outline,
        image_size=(192, 112),
        pyramid_levels=3,
        head_depth=2,
        anchor_sizes=(12, 24, 48),
        fpn_channels=32,
        score_thresh=0.0,
    )
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    model.visuomotor.set_cell_joints(torch.rand(512, 6))
    model.tokenizer = tok
    model.joint_limits = None
    model.config = cfg  # as model.checkpoint.load sets them

    ds = ShardDataset(shard_dir, "val", input_size=cfg.input_size, tokenizer=tok, crop=cfg.board_region())
    item = next(iter(ds))
    assert all((c.outline is not None) is outline for c in ds.crops.values())
    batch = collate([item])
    with torch.inference_mode():
        dets, joints = model(list(batch["image"]), batch["tokens"], batch["token_mask"], camera=batch["camera"])

    # the same sample as a user has it: the stored JPEG decoded, the background's calibration
    k = rows.column("sentence").to_pylist().index(item["sentence"])
    image = decode_image(memoryview(rows.column("image")[k].as_buffer()), (990, 540))
    calib = json.loads((dirs["calibration"] / f"{item['background_id']}.json").read_text())
    with torch.inference_mode():
        pred = predict(model, image, item["sentence"], score_threshold=0.0, calibration=calib)
    np.testing.assert_allclose(pred.joints_norm, joints[0].numpy(), atol=1e-6)
    crop = board_crop(scaled_camera(calib, (990, 540)), (990, 540), cfg.board_region(), cfg.input_size)
    np.testing.assert_allclose(crop.as_vector(), item["crop"].numpy())
    want = crop.boxes_from_crop(dets[0]["boxes"][: len(pred.boxes)].numpy())
    np.testing.assert_allclose(pred.boxes, want, atol=1e-3)
