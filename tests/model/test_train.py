"""The `train` stage's loop: loss goes down, kill-and-rerun resumes exactly, DDP ranks agree.

The loop runs on a small in-memory stand-in for ShardDataset (same item format, same
set_epoch/skip/rank semantics) and the real `model.batch.collate`. This file doubles as the
worker script the subprocess tests start (`python tests/model/test_train.py <args.json>`).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import IterableDataset

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from core.errors import InputError  # noqa: E402
from core.nico_arm import JOINT_LOWER, JOINT_NAMES  # noqa: E402
from core.rng import rng_for  # noqa: E402
from model.batch import collate  # noqa: E402
from model.checkpoint import load  # noqa: E402
from model.config import ModelConfig  # noqa: E402
from model.network import build_model  # noqa: E402
from model.training import Batches, TrainParams, build_tokenizer, init_distributed, to_device, train  # noqa: E402
from model.vocab import Tokenizer  # noqa: E402
from pipeline.train import run  # noqa: E402
from tests.fixtures.project import PARAMS, merged, train_params  # noqa: E402
from tests.fixtures.project import tiny_config as small_config  # noqa: E402

SIZE = (248, 136)
COLOURS = ["red", "green", "blue", "yellow"]


class FakeShards(IterableDataset):
    """Items in ShardDataset's format; epoch order from (seed, epoch); rank r takes r, r+world, ..."""

    def __init__(self, n: int, tokenizer: Tokenizer, seed: int = 0, shuffle: bool = True):
        super().__init__()
        self.n, self.tokenizer, self.seed, self.shuffle = n, tokenizer, seed, shuffle
        d = torch.distributed
        up = d.is_available() and d.is_initialized()
        self.rank, self.world = (d.get_rank(), d.get_world_size()) if up else (0, 1)
        self.epoch, self._skip = 0, 0
        self.seen: list[str] = []  # sample ids this rank yielded (workers=0 in these tests)

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self._skip = epoch, 0

    def skip(self, n: int) -> None:
        self._skip = n

    def __len__(self) -> int:
        return len(range(self.rank, self.n, self.world))

    def order(self) -> np.ndarray:
        rows = rng_for(self.seed, "fake", self.epoch).permutation(self.n) if self.shuffle else np.arange(self.n)
        return rows[self.rank :: self.world][self._skip :]

    def __iter__(self):
        for i in self.order():
            item = make_item(int(i), self.tokenizer)
            self.seen.append(item["sample_id"])
            yield item


def sentence(i: int) -> str:
    return f"pick up the {COLOURS[i % 4]} block on the {'left' if i % 2 else 'right'}"


# every ShardDataset item carries its camera (fx, fy, cx, cy, R, t); the tiny models ignore it
CAMERA = torch.tensor([714.0, 691.0, 497.0, 268.0, 1, 0, 0, 0, -1, 0, 0, 0, -1, -0.12, 0.12, 0.6])


def make_item(i: int, tokenizer: Tokenizer) -> dict:
    """A grey image with 1-3 coloured rectangles; the target's box position sets the joints."""
    rng = rng_for(0, "fake item", i)
    w, h = SIZE
    image = torch.full((3, h, w), 0.5)
    boxes, labels = [], []
    for k in range(1 + i % 3):
        x, y = float(rng.integers(5, w - 60)), float(rng.integers(5, h - 60))
        bw, bh = float(rng.integers(25, 55)), float(rng.integers(25, 55))
        label = (i + k) % 16
        image[:, int(y) : int(y + bh), int(x) : int(x + bw)] = torch.tensor([(label % 3) / 2, (label % 5) / 4, 0.9])[
            :, None, None
        ]
        boxes.append([x, y, x + bw, y + bh])
        labels.append(label)
    b = boxes[0]
    joints = torch.tensor([b[0] / w, b[1] / h, b[2] / w, b[3] / h, 0.5, (i % 4) / 4], dtype=torch.float32)
    s = sentence(i)
    return dict(
        image=image,
        boxes=torch.tensor(boxes),
        labels=torch.tensor(labels),
        joints=joints,
        joints_rad=joints * 2 - 1,
        target_box=torch.tensor(b),
        target_label=labels[0],
        target_cell=torch.tensor([i % 8, i % 7, 0]),
        sample_id=f"S{i:03d}",
        sentence=s,
        variant=i % 4,
        n_blocks=len(boxes),
        tokens=torch.tensor(tokenizer.encode(s)),
        background_id="bg00",
        camera=CAMERA,
    )


def tokenizer_for(n: int) -> Tokenizer:
    return build_tokenizer([sentence(i) for i in range(n)], max_tokens=12, source="fake")


def tiny_config(vocab: int, **kw) -> ModelConfig:
    return small_config(**{"input_size": SIZE, "vocab_size": vocab, "max_tokens": 12, "fpn_channels": 64, **kw})


def tiny_params(**kw) -> TrainParams:
    # the paper's optimiser and schedule (params.yaml's recipe differs), short
    base = dict(
        iterations=6,
        seed=3,
        lr=1e-4,
        plateau_every=3,
        checkpoint_every=2,
        log_every=1,
        workers=0,
        batch_size=1,
        optimizer="adam",
        weight_decay=0.0,
        warmup=0,
        schedule="plateau",
        grad_clip=0.0,
    )
    return train_params(**{**base, **kw})


def fixed_loss(model: torch.nn.Module, tokenizer: Tokenizer, n: int) -> float:
    """Mean total loss over the first n fake samples (no dropout in the tiny config)."""
    model.train()
    total = 0.0
    with torch.no_grad():
        for i in range(n):
            x = to_device(collate([make_item(i, tokenizer)]), torch.device("cpu"), (8, 8))
            total += float(model(x["images"], x["tokens"], x["token_mask"], x["targets"], x["joints"])[0]["total"])
    return total / n


# ----------------------------------------------------------------------------- tests


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def test_batches_resume_where_they_stopped():
    tok = tokenizer_for(7)
    ds = FakeShards(7, tok, seed=1)
    full = Batches(ds, collate, 1, 0)
    ids = [next(full)["sample_id"][0] for _ in range(17)]  # 2 epochs and a bit
    assert sorted(ids[:7]) == sorted(ids[7:14]) and ids[:7] != ids[7:14]  # reshuffled per epoch
    part = Batches(FakeShards(7, tok, seed=1), collate, 1, 0)
    for _ in range(9):
        next(part)
    assert (part.epoch, part.position) == (1, 2)
    resumed = Batches(FakeShards(7, tok, seed=1), collate, 1, 0, epoch=1, position=2)
    assert [next(resumed)["sample_id"][0] for _ in range(8)] == ids[9:17]


def test_training_reduces_the_loss_and_writes_models(tmp_path):
    n = 4
    tok = tokenizer_for(n)
    cfg = tiny_config(len(tok))
    settings = tiny_params(iterations=16, checkpoint_every=8, plateau_every=100, lr=5e-4)
    torch.manual_seed(int(rng_for(settings.seed, "train", "init").integers(2**31)))
    before = fixed_loss(build_model(cfg), tok, n)  # the same initial weights train() starts from
    out = train(
        cfg,
        tok,
        FakeShards(n, tok, seed=settings.seed),
        collate,
        settings,
        tmp_path / "models",
        tmp_path / "state",
        tmp_path / "live",
        data_id="fake",
    )
    assert out.step == 16 and out.resumed_from == 0
    model = load(tmp_path / "models")
    assert model.tokenizer == tok and model.step == 16
    assert Tokenizer.load(tmp_path / "models" / "vocab.json") == tok
    conf = json.loads((tmp_path / "models" / "config.json").read_text())
    assert ModelConfig.from_dict(conf["model"]) == cfg and conf["train"]["iterations"] == 16
    after = fixed_loss(model, tok, n)
    assert after < 0.9 * before, (before, after)
    metrics = json.loads((tmp_path / "live" / "metrics.json").read_text())
    assert set(metrics["train"]["loss"]) == {"reg", "cls", "vis", "total"} and metrics["step"] == 16
    vis = (tmp_path / "live" / "plots" / "metrics" / "train" / "loss" / "vis.tsv").read_text().splitlines()
    assert len(vis) == 1 + 16
    # A rerun with the same configuration finds the finished state and only rewrites models/.
    again = train(
        cfg,
        tok,
        FakeShards(n, tok, seed=settings.seed),
        collate,
        settings,
        tmp_path / "models2",
        tmp_path / "state",
        tmp_path / "live",
        data_id="fake",
    )
    assert again.resumed_from == 16 and (tmp_path / "models2" / "model.pt").exists()
    assert json.loads((tmp_path / "live" / "metrics.json").read_text())["step"] == 16  # the trained step, kept


def test_plateau_reduces_the_learning_rate(tmp_path):
    """lr 0 cannot improve the monitored loss: after patience + 1 checks the lr is cut."""
    tok = tokenizer_for(2)
    settings = tiny_params(
        iterations=4, lr=1e-12, plateau_every=1, plateau_patience=2, plateau_factor=0.1, checkpoint_every=100
    )
    out = train(
        tiny_config(len(tok)),
        tok,
        FakeShards(1, tok, shuffle=False),
        collate,
        settings,
        tmp_path / "m",
        tmp_path / "s",
        tmp_path / "l",
        data_id="fake",
    )
    assert out.lr == pytest.approx(1e-13)


def test_warmup_then_cosine_decay(tmp_path):
    """The CPU recipe's schedule: linear warm-up from lr / 100, then cosine to 0 at `iterations`."""
    from model.training import warmup_factor

    assert warmup_factor(0, 10) == pytest.approx(0.01) and warmup_factor(5, 10) == pytest.approx(0.505)
    assert warmup_factor(10, 10) == 1.0 and warmup_factor(3, 0) == 1.0
    tok = tokenizer_for(2)
    settings = tiny_params(
        iterations=8,
        lr=1e-3,
        schedule="cosine",
        warmup=2,
        optimizer="adamw",
        weight_decay=0.1,
        grad_clip=1.0,
        checkpoint_every=100,
    )
    out = train(
        tiny_config(len(tok)),
        tok,
        FakeShards(2, tok),
        collate,
        settings,
        tmp_path / "m",
        tmp_path / "s",
        tmp_path / "l",
        data_id="fake",
    )
    assert out.lr == pytest.approx(0.0, abs=1e-12)  # cosine reaches 0 at the last iteration
    lrs = [
        float(line.split("\t")[-1])
        for line in (tmp_path / "l" / "plots" / "metrics" / "train" / "lr.tsv").read_text().splitlines()[1:]
    ]
    assert lrs == sorted(lrs, reverse=True) and lrs[0] < 1e-3


def test_adamw_leaves_norms_and_biases_undecayed():
    from model.training import make_optimizer

    model = build_model(tiny_config(5))
    opt = make_optimizer(model, tiny_params(optimizer="adamw", weight_decay=0.05))
    assert isinstance(opt, torch.optim.AdamW)
    decayed, plain = opt.param_groups
    assert decayed["weight_decay"] == 0.05 and plain["weight_decay"] == 0.0
    assert all(p.ndim > 1 for p in decayed["params"]) and all(p.ndim <= 1 for p in plain["params"])
    assert make_optimizer(model, tiny_params()).param_groups[0]["weight_decay"] == 0.0  # the paper's Adam


def test_stage_on_real_shards(tmp_path, monkeypatch):
    """pipeline.train.run() end to end on shards written by the shards stage's own fixtures
    (ShardDataset, DataLoader worker, vocabulary from the train sentences)."""
    from tests.fixtures.shards import fixture_params, make_inputs, run_stage

    dirs = make_inputs(tmp_path / "data")
    run_stage(dirs, fixture_params())
    params = {
        "seed": 7,
        "backgrounds": {"board": PARAMS["backgrounds"]["board"]},
        "train": merged(
            PARAMS["train"],
            {
                "backbone": "resnet18",
                "input_size": list(SIZE),
                "iterations": 3,
                "seed": 1,
                "checkpoint_every": 2,
                "log_every": 1,
                "workers": 1,
                "plateau_every": 2,
                "warmup": 0,
                "fpn_channels": 32,
                "language": {"max_tokens": 8, "d_model": 16, "heads": 2, "layers": 1, "ff_dim": 32},
                "visuomotor": {"hidden": [32, 32], "replay": 64, "replay_batch": 8},
                "refit": {"steps": 40, "batch": 8},
            },
        ),
    }
    out = run(
        params, dirs["out"], tmp_path / "models", tmp_path / "state", tmp_path / "live", dirs["ik"] / "grid.parquet"
    )
    assert out.step == 3 and {"reg", "cls", "vis", "ground", "total"} <= set(out.losses)
    model = load(tmp_path / "models")
    from model.data import sentences

    assert model.tokenizer == Tokenizer.build(sentences(dirs["out"], "train"))
    assert model.config.input_size == SIZE and model.step == 3
    from core.shards import joint_limits

    _, lo, hi = joint_limits(dirs["out"])  # the training split's min/max, not the joint limits
    assert model.joint_limits["names"] == list(JOINT_NAMES) and model.joint_limits["normalisation"] == "train_minmax"
    assert model.joint_limits["lower"] == pytest.approx(lo.tolist()) and model.joint_limits["upper"] == pytest.approx(
        hi.tolist()
    )
    assert lo[0] > JOINT_LOWER[0]
    published = {p: p.read_bytes() for p in (tmp_path / "live").rglob("*") if p.is_file()}
    assert any(p.name == "cell.tsv" for p in published)  # params.yaml's cell head logs its loss
    summary = json.loads((tmp_path / "live" / "metrics.json").read_text())["train"]["refit"]
    assert summary["loss_after"] < summary["loss_before"]

    # another refit resumes the finished run (no step trained again) and changes only the cell MLP
    # and its prior's width; the first refit again gives the first model's bytes
    refitted = (tmp_path / "models" / "model.pt").read_bytes()
    plain = {**params, "train": merged(params["train"], {"refit": {"steps": 0, "support": False}})}
    out = run(plain, dirs["out"], tmp_path / "plain", tmp_path / "state", tmp_path / "l3", dirs["ik"] / "grid.parquet")
    assert out.resumed_from == 3 and out.step == 3
    a, b = model.state_dict(), load(tmp_path / "plain").state_dict()
    changed = {k for k in a if not torch.equal(a[k], b[k])}
    assert changed and all(k.startswith("visuomotor.mlp.") or k == "visuomotor.log_sigma" for k in changed)
    run(params, dirs["out"], tmp_path / "again", tmp_path / "state", tmp_path / "l4", dirs["ik"] / "grid.parquet")
    assert (tmp_path / "again" / "model.pt").read_bytes() == refitted
    # and the summary of the first run: the trained step, not dvclive's resumed step + 1
    assert (tmp_path / "l4" / "metrics.json").read_bytes() == published[tmp_path / "live" / "metrics.json"]

    # a new run that fails mid-training (here: its third batch) leaves the published curves as they were
    import model.training.loop as loop

    calls = {"n": 0}
    real = loop.to_device

    def failing(*args, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("stopped in the middle of training")
        return real(*args, **kw)

    monkeypatch.setattr(loop, "to_device", failing)
    again = {**params, "train": {**params["train"], "seed": 2}}
    with pytest.raises(RuntimeError, match="middle"):
        run(again, dirs["out"], tmp_path / "models", tmp_path / "state", tmp_path / "live", dirs["ik"] / "grid.parquet")
    assert {p: p.read_bytes() for p in (tmp_path / "live").rglob("*") if p.is_file()} == published
    monkeypatch.undo()

    params["train"]["language"]["max_tokens"] = 2
    with pytest.raises(InputError, match="max_tokens"):
        run(params, dirs["out"], tmp_path / "m2", tmp_path / "s2", tmp_path / "l2", dirs["ik"] / "grid.parquet")


def _args_file(tmp_path: Path, **kw) -> Path:
    args = {"n": 6, "out": str(tmp_path), "iterations": 10, "checkpoint_every": 2, "dump": False, **kw}
    p = tmp_path / f"args-{len(list(tmp_path.glob('args-*')))}.json"
    p.write_text(json.dumps(args))
    return p


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def test_kill_and_rerun_resumes_at_the_saved_step(tmp_path):
    (tmp_path / "run").mkdir()
    args = _args_file(tmp_path / "run", iterations=10)
    state = tmp_path / "run" / "state" / "state.pt"
    proc = subprocess.Popen([sys.executable, __file__, str(args)], env=_env(), stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not state.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, f"finished or failed before the kill: {proc.stderr.read()[-2000:]}"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (tmp_path / "run" / "models" / "model.pt").exists()
    rerun = subprocess.run(
        [sys.executable, __file__, str(args)], env=_env(), capture_output=True, text=True, timeout=180
    )
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    resumed = [ln for ln in rerun.stderr.splitlines() if "resuming from" in ln]
    assert resumed, rerun.stderr[-2000:]
    step = int(resumed[0].split(" at step ")[1].split()[0])
    assert 2 <= step < 10 and step % 2 == 0
    assert load(tmp_path / "run" / "models").step == 10
    # Every step is logged exactly once across the two runs.
    steps = [
        int(ln.split("\t")[0])
        for ln in (tmp_path / "run" / "live" / "plots" / "metrics" / "train" / "loss" / "total.tsv")
        .read_text()
        .splitlines()[1:]
    ]
    assert steps == list(range(1, 11))
    # The interrupted-and-resumed run ends with the weights of an uninterrupted one.
    (tmp_path / "ref").mkdir()
    ref = subprocess.run(
        [sys.executable, __file__, str(_args_file(tmp_path / "ref", iterations=10))],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert ref.returncode == 0, ref.stderr[-3000:]
    a = load(tmp_path / "run" / "models").state_dict()
    b = load(tmp_path / "ref" / "models").state_dict()
    assert all(torch.allclose(a[k].float(), b[k].float(), atol=1e-6) for k in a)


def test_ddp_two_cpu_processes_agree(tmp_path):
    args = _args_file(tmp_path, iterations=3, checkpoint_every=3, dump=True)  # one epoch: 3 samples each
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", __file__, str(args)]
    res = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-4000:]
    assert "2 process(es)" in res.stderr
    w0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    w1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    seen0, seen1 = json.loads((tmp_path / "seen0.json").read_text()), json.loads((tmp_path / "seen1.json").read_text())
    assert not set(seen0) & set(seen1) and len(seen0) == len(seen1) == 3  # 6 samples split, no duplicates
    assert w0.keys() == w1.keys()
    differ = [k for k in w0 if not torch.equal(w0[k], w1[k])]
    assert not differ, differ
    torch.manual_seed(int(rng_for(tiny_params().seed, "train", "init").integers(2**31)))
    start = build_model(tiny_config(len(tokenizer_for(6)))).state_dict()
    assert any(not torch.equal(w0[k], start[k]) for k in w0 if k.endswith("weight"))  # it did train
    assert load(tmp_path / "models").step == 3


# ----------------------------------------------------------------------------- worker


def _worker(args_path: str) -> None:
    args = json.loads(Path(args_path).read_text())
    out = Path(args["out"])
    d = init_distributed()
    tok = tokenizer_for(args["n"])
    ds = FakeShards(args["n"], tok, seed=3)
    settings = tiny_params(iterations=args["iterations"], checkpoint_every=args["checkpoint_every"])
    outcome = train(
        tiny_config(len(tok)),
        tok,
        ds,
        collate,
        settings,
        out / "models",
        out / "state",
        out / "live",
        data_id="fake",
        dist=d,
    )
    if args["dump"]:
        torch.save(outcome.model.state_dict(), out / f"rank{d.rank}.pt")
        (out / f"seen{d.rank}.json").write_text(json.dumps(ds.seen))
    if d.world > 1:
        torch.distributed.destroy_process_group()


if __name__ == "__main__":
    _worker(sys.argv[1])


def test_the_settings_record_holds_crop_jitter_only_where_set() -> None:
    """config.json and the resume fingerprint: a key added after the recorded runs only where set,
    so that an unchanged recipe writes the bytes it wrote before."""
    from model.training.params import TrainParams
    from pipeline.params.all_sections import load_all_params

    train = load_all_params()["train"]
    off = TrainParams.from_params({**train, "crop_jitter": {"scale": 0.0, "shift": 0.0}})
    on = TrainParams.from_params({**train, "crop_jitter": {"scale": 0.15, "shift": 0.0}})
    assert "crop_jitter" not in off.record() and on.record()["crop_jitter"] == {"scale": 0.15, "shift": 0.0}
    assert {k: v for k, v in on.record().items() if k != "crop_jitter"} == off.record()
