"""The benches run as modules (`python -m bench.<name>` from the project root) without path hacks,
and write their figures as JSON (bench.figures)."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from tests.fixtures.pipeline_repo import env

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "bench"
BENCHES = sorted(p.stem for p in BENCH.glob("*.py") if p.stem not in ("__init__", "figures"))


def test_the_benches_are_found():
    assert set(BENCHES) >= {
        "calibration_accuracy",
        "geometry_oracle",
        "ik_speed",
        "loader_speed",
        "render_speed",
        "train_step",
    }


@pytest.mark.parametrize("name", BENCHES)
def test_bench_runs_as_a_module(name):
    """--help imports the module and its top-level imports; env() drops PYTHONPATH, so only the
    project root (the working directory of `python -m`) and the installed packages are on the path."""
    e = env()
    assert "PYTHONPATH" not in e
    proc = subprocess.run(
        [sys.executable, "-m", f"bench.{name}", "--help"], cwd=ROOT, env=e, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "usage:" in proc.stdout
    if name != "geometry_oracle":  # it writes reports/learning/geometry_oracle.json (--out)
        assert "--json" in proc.stdout


def test_no_path_hacks_in_bench():
    offenders = [p.name for p in sorted(BENCH.glob("*.py")) if "sys.path" in p.read_text() or "E402" in p.read_text()]
    assert not offenders


def test_write_figures(tmp_path):
    from bench.figures import write_figures

    figures = {
        "rate": np.float64(2.5),
        "n": np.int64(3),
        "ok": np.bool_(True),
        "xs": np.arange(3),
        "nested": {"ms": [np.float32(1.5), 2.0]},
        "label": "990 x 540",
    }
    out = write_figures("demo", figures, tmp_path / "sub" / "demo.json")
    assert out == tmp_path / "sub" / "demo.json"
    doc = json.loads(out.read_text())
    assert doc["bench"] == "demo"
    assert doc["figures"] == {
        "rate": 2.5,
        "n": 3,
        "ok": True,
        "xs": [0, 1, 2],
        "nested": {"ms": [1.5, 2.0]},
        "label": "990 x 540",
    }
    ctx = doc["context"]
    assert ctx["argv"] == list(sys.argv)
    assert ctx["host"] == platform.node()
    assert ctx["cpu_count"] == os.cpu_count()
    utc = datetime.fromisoformat(ctx["utc"])
    assert utc.utcoffset() is not None and utc.utcoffset().total_seconds() == 0
    assert sorted(tmp_path.rglob("*")) == [tmp_path / "sub", out]  # no temporary file left behind


def test_write_figures_default_path(tmp_path, monkeypatch):
    from bench import figures

    assert figures.REPORT_DIR == ROOT / "reports" / "bench"
    monkeypatch.setattr(figures, "REPORT_DIR", tmp_path / "reports" / "bench")
    out = figures.write_figures("loader_speed", {"images_per_s": 1.0})
    assert out == tmp_path / "reports" / "bench" / "loader_speed.json"
    assert json.loads(out.read_text())["figures"] == {"images_per_s": 1.0}


def test_grounding_error_classes():
    """bench.grounding_errors tells the block attended from the cell picked."""
    from bench.grounding_errors import CLASSES, classify

    target = np.array([[10.0, 10.0, 20.0, 20.0]])
    other = np.array([[30.0, 10.0, 40.0, 20.0]])
    near_target = np.array([[11.0, 10.0, 21.0, 20.0]])  # IoU 0.82 with the target
    assert classify(near_target, target, other, (1, 2, 3), (1, 2, 3)) == CLASSES[0]
    assert classify(near_target, target, other, (1, 2, 4), (1, 2, 3)) == "right block, wrong level"
    assert classify(near_target, target, other, (2, 2, 3), (1, 2, 3)) == "right block, wrong x-y"
    assert classify(near_target, target, other, (1, 3, 2), (1, 2, 3)) == "right block, wrong x-y and level"
    assert classify(other + 1, target, other, (1, 2, 3), (1, 2, 3)) == "other block"
    assert classify(np.array([[60.0, 60.0, 70.0, 70.0]]), target, other, (1, 2, 3), (1, 2, 3)) == "no block"
    assert classify(near_target, target, other[:0], (1, 2, 3), (1, 2, 3)) == CLASSES[0]  # a lone block


def test_a_bench_names_a_bad_input_in_one_line(capsys):
    from bench.figures import run_cli
    from core.errors import InputError

    def main() -> None:
        raise InputError("/nowhere/models", "checkpoint", "cannot read")

    assert run_cli(main) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "/nowhere/models" in err and "Traceback" not in err
    assert run_cli(lambda: None) == 0


def test_a_missing_checkpoint_ends_grounding_errors_without_a_traceback(tmp_path):
    missing = tmp_path / "models"
    out = subprocess.run(
        [sys.executable, "-m", "bench.grounding_errors", "--checkpoint", str(missing), "--max-samples", "4"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 1
    assert str(missing) in out.stderr and "Traceback" not in out.stderr


def test_the_level_breakdown_tells_too_low_from_too_high():
    from bench.grounding_errors import by_target_level

    rows = [
        {"cell": (1, 2, 0), "true_cell": (1, 2, 1)},  # too low: the stack under the target missed
        {"cell": (1, 2, 1), "true_cell": (1, 2, 1)},
        {"cell": (3, 2, 2), "true_cell": (1, 2, 1)},  # another square: neither
        {"cell": (1, 2, 2), "true_cell": (1, 2, 1)},  # too high
        {"cell": (0, 0, 0), "true_cell": (0, 0, 0)},
    ]
    levels = by_target_level(rows)
    assert levels["0"] == {
        "samples": 1,
        "cell_right": 1.0,
        "square_right_level_too_low": 0.0,
        "square_right_level_too_high": 0.0,
    }
    assert levels["1"]["samples"] == 4 and levels["1"]["cell_right"] == 0.25
    assert levels["1"]["square_right_level_too_low"] == 0.25 and levels["1"]["square_right_level_too_high"] == 0.25


def _camera_at(centre, R) -> dict:
    """A 320 x 192 camera {K, R, t} at `centre` (board frame, m) with rotation R (board -> camera)."""
    R = np.asarray(R, float)
    K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 96.0], [0.0, 0.0, 1.0]])
    return {"K": K, "R": R, "t": -R @ np.asarray(centre, float)}


def test_the_level_cue_is_small_looking_down_and_a_block_high_looking_across():
    """A camera straight above the board sees a block one level up grow, not move (ratio ~0); one
    level with the blocks and looking along the board sees it rise by its own height (ratio ~1)."""
    from bench.grounding_errors import level_cue
    from model.config import BoardConfig

    board = BoardConfig()
    down = _camera_at([0.12, 0.12, 1.0], [[1, 0, 0], [0, -1, 0], [0, 0, -1]])  # optical axis along -z
    across = _camera_at([0.12, -0.8, 0.1], [[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # along +y, image up = +z
    cue = level_cue({"down": down, "across": across}, board)
    assert abs(cue["down"]["ratio"]) < 0.1
    assert 0.9 < cue["across"]["ratio"] < 1.1
    assert cue["across"]["height_px"] > 0 and set(cue["down"]) == {"shift_px", "height_px", "ratio"}


def test_the_box_error_is_per_edge():
    from bench.grounding_errors import box_error

    rows = [
        {"attended": np.array([[11.0, 10.0, 21.0, 22.0]]), "target": np.array([[10.0, 10.0, 20.0, 20.0]])},
        {"attended": np.array([[9.0, 10.0, 19.0, 20.0]]), "target": np.array([[10.0, 10.0, 20.0, 20.0]])},
    ]
    e = box_error(rows)
    assert e["mean"] == [0.0, 0.0, 0.0, 1.0] and e["std"] == [1.0, 0.0, 1.0, 1.0]
    assert e["median_abs"] == [1.0, 0.0, 1.0, 1.0]


def test_the_oracles_level_figures_tell_a_wrong_level_from_a_wrong_square():
    """Three samples: right cell; the right square one level too high; a wrong square at the right
    level. With the level given, the first two are right and the third stays wrong."""
    import torch

    from bench.geometry_oracle import level_figures
    from model.grounding import GroundedReachHead
    from tests.fixtures.project import BOARD

    head = GroundedReachHead(8, 9, 8, (320, 192), (320, 192), hidden=(8,), camera=True, reach="cell")
    head.set_cell_joints(torch.rand(512, 6, generator=torch.Generator().manual_seed(0)))
    cells = np.array([[2, 3, 0], [4, 4, 1], [5, 1, 0]])
    true = torch.tensor([(x * 8 + y) * 8 + z for x, y, z in cells])
    logits = torch.zeros(3, 512)
    logits[0, true[0]] = 5.0
    logits[1, true[1] + 1], logits[1, true[1]] = 5.0, 4.0  # one level up first, the target's cell next
    logits[2, ((5 * 8 + 2) * 8) + 0] = 5.0  # the square beside the target's, on its level
    figures = level_figures(logits, true, head, cells, np.zeros(6), np.ones(6), BOARD)
    assert figures["val_cell_accuracy"] == pytest.approx(1 / 3)
    assert figures["val_level_accuracy"] == pytest.approx(2 / 3)
    assert figures["val_square_accuracy_at_right_level"] == pytest.approx(1 / 2)
    assert figures["val_cell_accuracy_level_given"] == pytest.approx(2 / 3)
    assert 0.0 <= figures["val_reach_success_mode"] <= figures["val_reach_success_level_given"] <= 1.0


def _cell_head():
    import torch

    from model.grounding import GroundedReachHead

    head = GroundedReachHead(8, 9, 8, (320, 192), (320, 192), hidden=(16,), camera=True, reach="cell")
    head.set_cell_joints(torch.rand(512, 6, generator=torch.Generator().manual_seed(0)))
    return head


def test_the_refit_fits_the_cell_mlp_alone_to_its_rows():
    """model.training.refit (train.refit, bench.cell_refit): the refit lowers the cells' cross-entropy
    on the rows it fits, changes only the MLP and the prior's width, and is the same for the same seed."""
    import torch
    from torch.nn import functional as F

    from model.training.refit import refit_cell_mlp

    rows = torch.Generator().manual_seed(1)
    geometry = torch.randn(64, 8 * 4 + 3 + 4 + 8 * 4, generator=rows)
    cells = torch.randint(0, 512, (64,), generator=rows)
    heads = [_cell_head(), _cell_head()]
    heads[1].load_state_dict(heads[0].state_dict())
    joints = heads[0].cell_joints[cells]
    with torch.no_grad():
        before_loss = float(F.cross_entropy(heads[0].cell_logits(geometry), cells))
    frozen = {k: v.clone() for k, v in heads[0].state_dict().items() if not k.startswith("mlp.") and k != "log_sigma"}
    for head in heads:
        refit_cell_mlp(head, geometry, joints, cells, steps=200, batch=16, lr=1e-2, seed=3)
    with torch.no_grad():
        assert float(F.cross_entropy(heads[0].cell_logits(geometry), cells)) < before_loss / 2
    after = heads[0].state_dict()
    assert all(torch.equal(after[k], v) for k, v in frozen.items())
    assert all(torch.equal(v, heads[1].state_dict()[k]) for k, v in after.items())


def test_the_support_leaves_no_probability_outside_the_training_targets_cells():
    import torch

    from model.training.refit import restrict_to_support

    head = _cell_head()
    seen = torch.tensor([3, 3, 70, 511])
    assert restrict_to_support(head, seen, 512) == 3
    geometry = torch.randn(10, 8 * 4 + 3 + 4 + 8 * 4, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        p = head.cell_logits(geometry).softmax(1)
    assert set(p.argmax(1).tolist()) <= {3, 70, 511}
    assert float(p[:, [3, 70, 511]].sum(1).min()) == pytest.approx(1.0)


def test_a_level_window_holds_the_box_and_the_column_under_it():
    """The window is 2 s square (s the box's larger side): the box centred in x, its top a quarter
    down, half the window's height under the box's top below it."""
    from bench.level_windows import window

    image = np.zeros((200, 300, 3), np.uint8)
    image[80:100, 140:160] = 255  # the box: 20 x 20 px from (140, 80)
    image[100:130, 140:160] = 100  # the column under it
    w = window(image, [140, 80, 160, 100], size=40)  # 40 px window of a 40 px square: 1:1
    assert w.shape == (40, 40, 3)
    assert (w[10:30, 10:30] == 255).all() and (w[:10, 10:30] == 0).all() and (w[10:30, :10] == 0).all()
    assert (w[30:40, 10:30] == 100).all()


def test_the_squash_shortens_a_window_about_the_boxs_top():
    """A stripe from the box's top (row 12 of 48) to row 36 keeps its top and is shortened by the
    drawn factor f in [0.5, 1]; grey (0 after normalising) below it."""
    import torch

    from bench.level_windows import squash

    x = torch.zeros(1, 1, 48, 48)
    x[0, 0, 12:36] = 1.0
    y = squash(x, 0.5, torch.Generator().manual_seed(0))[0, 0]
    f = 0.5 + 0.5 * float(torch.rand(1, generator=torch.Generator().manual_seed(0)))  # the factor squash drew
    end = 12 + 24 * f
    col = y[:, 24]
    assert 0.5 <= f < 1 and float(col[11]) < 1e-5 and float(col[12]) > 0.99
    assert torch.allclose(col[12 : int(end) - 1], torch.ones(int(end) - 13), atol=1e-5)
    assert torch.allclose(col[int(end) + 1 :], torch.zeros(47 - int(end)), atol=1e-5)


def test_the_sentence_prior_learns_what_a_sentence_says_of_the_level_on_top_of_fixed_logits() -> None:
    """Trained on base logits that favour level 0 everywhere, the prior learns to name level 1 where
    the sentence says "on top of" (and keeps 0 where it says "on the table")."""
    import torch

    from bench.level_windows import SentencePrior

    said = ["the red block on top of the blue block", "the red block on the table"] * 128
    levels = torch.tensor([1, 0] * 128)
    base = torch.zeros(len(said), 8)
    base[:, 0] = 2.0  # the image's logits: level 0 looks likelier
    language = {"max_tokens": 16, "d_model": 32, "heads": 2, "layers": 1, "ff_dim": 32, "dropout": 0.0}
    prior = SentencePrior(said, language, seed=0)
    before = (base[:2] + prior.logits(said[:2])).argmax(1)
    prior.fit(said, levels, base, epochs=20, seed=0)
    after = (base[:2] + prior.logits(said[:2])).argmax(1)
    assert before.tolist() == [0, 0] and after.tolist() == [1, 0]


def test_the_step_profile_sums_each_operators_self_time_into_its_kind():
    from bench.step_profile import OTHER, OpTime, kind_of, summarise

    assert kind_of("aten::convolution_backward") == "convolution backward"
    assert kind_of("aten::mkldnn_convolution") == "convolution forward"
    assert kind_of("aten::max_pool2d_with_indices") == "pooling"
    assert kind_of("aten::native_group_norm_backward") == "normalisation"
    assert kind_of("aten::nonzero") == OTHER
    ops = [
        # 2 steps: conv2d's total time holds its children's self time (the mkldnn call)
        OpTime("aten::conv2d", "[[8, 3, 192, 320]]", 10.0, 40_000.0, 2, 4_000_000_000),
        OpTime("aten::mkldnn_convolution", "[[8, 3, 192, 320]]", 30_000.0, 30_000.0, 2, 0),
        OpTime("aten::convolution_backward", "[[8, 64, 96, 160]]", 80_000.0, 80_000.0, 2, 0),
        OpTime("aten::max_pool2d_with_indices", "[[8, 64, 96, 160]]", 9_990.0, 9_990.0, 2, 0),
    ]
    s = summarise(ops, steps=2, top=2)
    assert s["ms_per_step"] == pytest.approx(60.0)
    kinds = {k["kind"]: k for k in s["kinds"]}
    assert kinds["convolution backward"]["ms_per_step"] == pytest.approx(40.0)
    assert kinds["convolution forward"]["ms_per_step"] == pytest.approx(15.005)
    assert sum(k["share"] for k in s["kinds"]) == pytest.approx(1.0)
    assert s["kinds"][0]["kind"] == "convolution backward"  # the largest first
    conv = s["conv_forward"]
    assert conv["gflop_per_step"] == pytest.approx(2.0)
    assert conv["gflop_per_s"] == pytest.approx(100.0)  # 4 GFLOP in 40 ms
    assert conv["backward_over_forward"] == pytest.approx(2.0)
    assert [o["name"] for o in s["top_ops"]] == ["aten::convolution_backward", "aten::mkldnn_convolution"]
    with pytest.raises(ValueError, match="steps must be positive"):
        summarise(ops, steps=0)


def test_a_grounded_copy_changes_the_config_and_keeps_the_weights(tmp_path):
    """bench.decoding / bench.on_board evaluate a copy of the model file with an inference option
    of the grounded head set otherwise; a head without it is refused by name."""
    import torch

    from bench.decoding import grounded_copy
    from model.checkpoint import load, save_model
    from model.network import build_model
    from model.vocab import Tokenizer
    from tests.fixtures.project import tiny_config

    torch.manual_seed(0)
    tok = Tokenizer.build(["pick up the red cube"])
    common = {"input_size": (248, 136), "vocab_size": len(tok), "max_tokens": 8, "fpn_channels": 32}
    cfg = tiny_config(**common, fusion="grounded", camera=True, loss_ground=1.0)
    save_model(tmp_path / "grounded" / "model.pt", build_model(cfg).eval(), cfg, tok, step=1)
    copy = grounded_copy(tmp_path / "grounded", {"on_board": True, "decode": "mode"}, tmp_path / "copy")
    before, after = load(tmp_path / "grounded"), load(copy)
    assert not before.visuomotor.on_board and after.visuomotor.on_board and after.visuomotor.decode == "mode"
    assert all(torch.equal(a, b) for a, b in zip(before.state_dict().values(), after.state_dict().values()))
    pooled = tiny_config(**common, fusion="pooled", pooled_size=(3, 4))
    save_model(tmp_path / "pooled" / "model.pt", build_model(pooled).eval(), pooled, tok, step=1)
    with pytest.raises(SystemExit, match="fusion 'pooled': on_board: options of the grounded head"):
        grounded_copy(tmp_path / "pooled", {"on_board": True}, tmp_path / "copy2")


def test_the_fast_paths_train_to_the_bits_of_torchvisions_parts():
    """bench.fast_paths' plain model (torchvision's transform, nn.MaxPool2d) and the model as built
    give bit-equal losses and weights over training steps from the same start."""
    import torch
    from torch import nn
    from torchvision.models.detection.transform import GeneralizedRCNNTransform

    from bench.fast_paths import plain
    from model.network import build_model
    from model.pooling import StemPoolReLU
    from tests.fixtures.project import tiny_config

    cfg = tiny_config(input_size=(128, 96), vocab_size=12, max_tokens=8, fpn_channels=16, dropout=0.1)
    models = []
    for fast in (True, False):
        torch.manual_seed(0)
        m = build_model(cfg).train()
        models.append(m if fast else plain(m))
    assert isinstance(models[0].backbone.body.maxpool, StemPoolReLU)
    assert isinstance(models[0].backbone.body.relu, nn.Identity)
    assert type(models[1].backbone.body.maxpool) is nn.MaxPool2d
    assert type(models[1].backbone.body.relu) is nn.ReLU
    assert type(models[1].transform) is GeneralizedRCNNTransform
    g = torch.Generator().manual_seed(1)
    images = torch.rand(2, 3, 96, 128, generator=g)
    targets = [{"boxes": torch.tensor([[10.0, 12.0, 30.0, 33.0]]), "labels": torch.tensor([1])} for _ in range(2)]
    tokens = torch.randint(1, 12, (2, 8), generator=g)
    joints = torch.rand(2, 6, generator=g)
    opts = [torch.optim.AdamW(m.parameters(), lr=1e-3) for m in models]
    for step in range(3):
        totals = []
        for m, opt in zip(models, opts):
            torch.manual_seed(step)
            losses, _ = m(images, tokens, tokens != 0, targets, joints)
            opt.zero_grad()
            losses["total"].backward()
            opt.step()
            totals.append(losses["total"].detach())
        assert torch.equal(totals[0], totals[1])
    assert all(torch.equal(a, b) for a, b in zip(models[0].state_dict().values(), models[1].state_dict().values()))


def test_the_loader_cost_sorts_each_step_by_the_batch_it_trained_on():
    """bench.loader_cost: step i runs from times[i - 1] to times[i] on draw i; the first two steps
    of each phase and the first `skip` of the run are left out."""
    from bench.loader_cost import KINDS, step_times_by_kind

    phase = 4
    kinds = [KINDS[(i // phase) % 3] for i in range(24)]
    seconds = {"loader": 7.0, "repeat_drawing": 6.0, "repeat": 5.0}
    durations = [seconds[k] for k in kinds]
    times = [sum(durations[: i + 1]) for i in range(24)]
    # kept from step 4: 6, 7 (repeat_drawing), 10, 11 (repeat), 14, 15 (loader), 18, 19, 22, 23
    assert step_times_by_kind(times, kinds, phase, skip=4) == {
        "loader": [7.0] * 2,
        "repeat_drawing": [6.0] * 4,
        "repeat": [5.0] * 4,
    }
    assert step_times_by_kind(times, kinds, phase, skip=0)["loader"] == [7.0] * 4  # and 2, 3
