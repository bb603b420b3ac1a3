"""The model learns: the CPU recipe fits a handful of training samples within a couple of minutes.

It fails when the model cannot learn (e.g. joints that ignore the input, a detection loss that
does not fall): the joints MSE on the samples it trained on must fall well under the constant
predictor's, and the focal loss must fall."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from model.batch import collate
from model.config import ModelConfig
from model.data import ShardDataset, sentences
from model.training import train
from model.training.precision import resolve_precision
from model.vocab import Tokenizer
from tests.fixtures.evaluate import make_inputs
from tests.fixtures.project import train_params

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

SIZE = (248, 136)


def recipe_config(vocab: int, **kw) -> ModelConfig:
    """params.yaml's recipe (GroupNorm, grounded fusion with the camera, replay, scaled anchors),
    small. (The fixture's boxes are drawn on a grid, not projected through its cameras, so the MLP
    leans on the plain box part of the geometry; tests/model/test_grounding.py checks the rays.)"""
    scale = SIZE[0] / 990
    base = dict(
        backbone="resnet18",
        input_size=SIZE,
        norm="group",
        fpn_channels=64,
        vocab_size=vocab,
        max_tokens=12,
        d_model=32,
        heads=2,
        layers=1,
        ff_dim=64,
        dropout=0.0,
        hidden=(64, 64),
        fusion="grounded",
        camera=True,
        loss_ground=1.0,
        replay=256,
        replay_batch=16,
        anchor_sizes=tuple(s * scale for s in (30, 53, 90, 100, 150)),
    )
    return ModelConfig.from_dict({**base, **kw})


def predict_joints(model: torch.nn.Module, batch: dict, tokens: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    model.eval()
    with torch.inference_mode():
        _, jp = model(list(batch["image"]), tokens, mask, camera=batch["camera"])
    return jp.numpy()


@pytest.mark.parametrize("precision", ["fp32", "auto"])
def test_the_recipe_fits_a_handful_of_samples(tmp_path: Path, precision: str) -> None:
    """10 training samples: 5 layouts x 2 sentences; where a layout's two sentences name different
    blocks, the image is the same and only the sentence tells the target. Both training precisions:
    float32, and params.yaml's `auto` where it picks bf16 (a CPU with AVX512_BF16 or AMX)."""
    if precision == "auto" and resolve_precision("auto", torch.device("cpu")) == "fp32":
        pytest.skip("train.precision auto is fp32 on this CPU: the fp32 case is the same run")
    dirs = make_inputs(tmp_path, distinct_targets=True)
    tok = Tokenizer.build(sentences(dirs["shards"], "train"))
    n = 10
    ds = ShardDataset(
        dirs["shards"], "train", input_size=SIZE, tokenizer=tok, shuffle=True, seed=0, batch_size=2, rows=range(n)
    )
    cfg = recipe_config(len(tok))
    settings = train_params(
        iterations=300,
        seed=0,
        batch_size=2,
        lr=1e-3,
        optimizer="adamw",
        weight_decay=1e-4,
        warmup=30,
        schedule="cosine",
        grad_clip=5.0,
        plateau_every=50,
        checkpoint_every=1000,
        log_every=20,
        workers=0,
        precision=precision,
    )
    out = train(cfg, tok, ds, collate, settings, tmp_path / "models", tmp_path / "state", tmp_path / "live", "fixture")
    curve = (tmp_path / "live" / "plots" / "metrics" / "train" / "loss" / "cls.tsv").read_text().splitlines()[1:]
    cls = [float(line.split("\t")[-1]) for line in curve]
    assert cls[-1] < 0.6 * cls[0], f"focal loss did not fall: {cls}"

    batch = collate(list(ShardDataset(dirs["shards"], "train", input_size=SIZE, tokenizer=tok, rows=range(n))))
    true = batch["joints"].numpy()
    const = float(((true.mean(0, keepdims=True) - true) ** 2).mean())
    pred = predict_joints(out.model, batch, batch["tokens"], batch["token_mask"])
    mse = float(((pred - true) ** 2).mean())
    assert mse < 0.5 * const, f"joints MSE {mse:.5f} vs constant {const:.5f}: the model did not fit"
    # Same image, the other sample's sentence: the joints must follow the sentence.
    layout = [sid.split("_")[0] for sid in batch["sample_id"]]
    partner = [next(j for j in range(n) if j != i and layout[j] == layout[i]) for i in range(n)]
    moved = [i for i in range(n) if np.abs(true[i] - true[partner[i]]).max() > 0.05]
    assert len(moved) >= 8, "fixture: too few layouts whose two sentences name different blocks"
    swapped = predict_joints(out.model, batch, batch["tokens"][partner], batch["token_mask"][partner])
    follow = float(((swapped[moved] - true[partner][moved]) ** 2).mean())
    stay = float(((swapped[moved] - true[moved]) ** 2).mean())
    assert follow < 0.5 * stay, (
        f"with the partner's sentence the joints stay near this sample's target "
        f"(MSE to the partner's {follow:.5f}, to its own {stay:.5f}): the sentence is not used"
    )
    assert np.isfinite(out.losses["total"])
