"""model.data (ShardDataset, collate) and model.vocab on shards built from the stage's fixtures."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
import torch.multiprocessing as tmp
from torch.utils.data import DataLoader

from core import blocks, joints, nico_arm
from core import shards as shards_contract
from core.errors import InputError
from model import data
from model.batch import collate
from model.data import ShardDataset
from model.vocab import PAD_ID, UNK_ID, Tokenizer
from tests.fixtures.shards import IMG_H, IMG_W, fixture_params, make_inputs, read_split, run_stage


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    dirs = make_inputs(tmp_path_factory.mktemp("data"))
    run_stage(dirs, fixture_params())  # train 19 rows: files of 10 + 9, row groups of <= 4
    return dirs["out"]


def ids(items) -> list[str]:
    out: list[str] = []
    for it in items:
        out += it["sample_id"] if isinstance(it["sample_id"], list) else [it["sample_id"]]
    return out


def test_vocab_roundtrip(tmp_path: Path) -> None:
    tok = Tokenizer.build(["Pick the red box", "pick the BLUE pyramid", "lift the red one"], min_count=1)
    assert tok.itos[:2] == ["<pad>", "<unk>"] and PAD_ID == 0
    assert tok.itos[2:4] == ["the", "pick"] or tok.itos[2:4] == ["the", "red"]  # most frequent first
    enc = tok.encode("PICK the green box")
    assert enc[2] == UNK_ID and 0 not in enc
    assert tok.decode(enc) == "pick the <unk> box"
    tok.save(tmp_path / "v.json")
    assert Tokenizer.load(tmp_path / "v.json") == tok and len(tok) == 10
    assert len(Tokenizer.build(["a a b"], min_count=2)) == 3
    (tmp_path / "bad.json").write_text('{"itos": ["x"]}')
    with pytest.raises(InputError, match="bad.json"):
        Tokenizer.load(tmp_path / "bad.json")


def test_items_and_metadata(shard_dir: Path) -> None:
    tok = Tokenizer.build(data.sentences(shard_dir, "train"))
    ds = ShardDataset(shard_dir, "train", input_size=(248, 136), tokenizer=tok)
    full = ShardDataset(shard_dir, "train")
    rows = read_split(shard_dir, "train").set_index("sample_id")
    assert len(ds) == len(rows) == 19
    assert shards_contract.class_names(shard_dir) == blocks.CLASS_NAMES
    names, lo, hi = shards_contract.joint_limits(shard_dir)
    assert names == nico_arm.JOINT_NAMES
    for it, it_full in zip(ds, full):
        r = rows.loc[it["sample_id"]]
        assert it["image"].shape == (3, 136, 248) and it["image"].dtype == torch.float32
        assert 0.0 <= float(it["image"].min()) and float(it["image"].max()) <= 1.0
        assert it_full["image"].shape == (3, IMG_H, IMG_W)
        assert data.image_tensor(r.image, (IMG_W, IMG_H), (500, 300)).shape == (3, 300, 500)  # no DCT reduction
        vis = [i for i, p in enumerate(r.present) if p]
        assert it["boxes"].shape == (len(vis), 4) and it["labels"].tolist() == [
            blocks.CLASS_INDEX[r.classes[i]] for i in vis
        ]
        assert it["levels"].tolist() == [r.cells[i][2] for i in vis]  # each box's block level
        scale = np.array([248 / IMG_W, 136 / IMG_H] * 2)
        np.testing.assert_allclose(it["boxes"].numpy(), np.stack([r.boxes[i] for i in vis]) * scale, rtol=1e-5)
        np.testing.assert_allclose(it_full["target_box"].numpy(), r.target_box, rtol=1e-6)
        assert it["target_label"] == blocks.CLASS_INDEX[r.target_class]
        assert tok.decode(it["tokens"]) == r.sentence.lower()
        np.testing.assert_allclose(
            joints.denormalise(it["joints"], lo, hi).numpy(), it["joints_rad"].numpy(), atol=1e-5
        )
        assert it["n_blocks"] == len(r.block_ids)
        # The target's colour shows inside its box (fixture JPEGs paint each box in its class colour).
        x1, y1, x2, y2 = (int(v) for v in it_full["target_box"])
        patch = it_full["image"][:, y1 + 8 : y2 - 8, x1 + 8 : x2 - 8].mean(dim=(1, 2)).numpy()
        want = np.array(blocks.COLOUR_RGB[r.target_class.split("_")[1]])
        if r.present[list(r.block_ids).index(r.target_block_id)]:
            assert np.abs(patch - np.round(want * 255) / 255).max() < 0.06, (it["sample_id"], patch, want)


def test_collate_pads_tokens(shard_dir: Path) -> None:
    tok = Tokenizer.build(["pick the red box", "a"])
    ds = ShardDataset(shard_dir, "val", input_size=(124, 68), tokenizer=tok)
    items = [next(iter(ds))] * 2
    items[1] = dict(items[1], tokens=torch.tensor([5], dtype=torch.long))
    b = collate(items)
    assert b["image"].shape == (2, 3, 68, 124)
    L = len(items[0]["tokens"])
    assert b["tokens"].shape == (2, L) and b["token_mask"].tolist()[1] == [True] + [False] * (L - 1)
    assert b["tokens"][1, 1:].eq(PAD_ID).all()
    assert b["joints"].shape == (2, 6) and b["target_label"].shape == (2,)
    assert isinstance(b["boxes"], list) and b["boxes"][0].shape[1] == 4 and isinstance(b["sample_id"][0], str)


def test_order_deterministic_and_complete(shard_dir: Path) -> None:
    on_disk = read_split(shard_dir, "train")["sample_id"].tolist()
    assert ids(ShardDataset(shard_dir, "train", input_size=(62, 34))) == on_disk
    a = ShardDataset(shard_dir, "train", input_size=(62, 34), shuffle=True, seed=3, shuffle_window=2)
    e0 = ids(a)
    assert sorted(e0) == sorted(on_disk) and e0 != on_disk and ids(a) == e0
    a.set_epoch(1)
    e1 = ids(a)
    assert sorted(e1) == sorted(on_disk) and e1 != e0
    b = ShardDataset(shard_dir, "train", input_size=(62, 34), shuffle=True, seed=4, shuffle_window=2)
    assert ids(b) != e0


@pytest.mark.parametrize("batch_size", [1, 3])
def test_workers_deliver_the_epoch_order_and_skip(shard_dir: Path, batch_size: int) -> None:
    kw = dict(input_size=(62, 34), shuffle=True, seed=5, batch_size=batch_size)
    ds = ShardDataset(shard_dir, "train", **kw)
    ds.set_epoch(2)
    want = ids(ds)
    batches = list(DataLoader(ds, batch_size=batch_size, num_workers=2, collate_fn=collate))
    assert ids(batches) == want
    # What crossed the process boundary (small tensors inline, images via shared memory) is intact.
    direct = {it["sample_id"]: it for it in ds}
    for b in batches:
        assert b["image"].shape == (len(b["sample_id"]), 3, 34, 62)
        for j, sid in enumerate(b["sample_id"]):
            assert torch.equal(b["image"][j], direct[sid]["image"]) and torch.equal(b["boxes"][j], direct[sid]["boxes"])
            assert torch.equal(b["joints"][j], direct[sid]["joints"]) and b["labels"][j].dtype == torch.long
    ds.skip(7)
    assert ids(DataLoader(ds, batch_size=batch_size, num_workers=2, collate_fn=collate)) == want[7:]
    ds.set_epoch(2)  # clears skip
    assert ids(DataLoader(ds, batch_size=batch_size, num_workers=2, collate_fn=collate)) == want


def test_two_ranks_split_without_duplicates(shard_dir: Path) -> None:
    ranks = [
        ShardDataset(shard_dir, "train", input_size=(62, 34), shuffle=True, seed=1, rank=r, world_size=2)
        for r in (0, 1)
    ]
    parts = [ids(DataLoader(d, batch_size=2, num_workers=2, collate_fn=collate)) for d in ranks]
    # The workers were given batch_size 1 but the loader 2: order changes, membership does not.
    assert [len(p) for p in parts] == [len(d) for d in ranks] == [10, 9]
    assert not set(parts[0]) & set(parts[1])
    assert sorted(parts[0] + parts[1]) == sorted(read_split(shard_dir, "train")["sample_id"])


def _dist_worker(rank: int, shard_dir: str, init: str, out: str) -> None:
    torch.distributed.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    try:
        ds = ShardDataset(shard_dir, "val", input_size=(62, 34), shuffle=True, seed=9)
        got = ids(ds)
        assert len(got) == len(ds)
        Path(out, f"rank{rank}.txt").write_text("\n".join(got))
    finally:
        torch.distributed.destroy_process_group()


def test_torch_distributed_ranks(shard_dir: Path, tmp_path: Path) -> None:
    tmp.spawn(_dist_worker, args=(str(shard_dir), f"file://{tmp_path / 'rdv'}", str(tmp_path)), nprocs=2)
    parts = [(tmp_path / f"rank{r}.txt").read_text().split("\n") for r in (0, 1)]
    assert [len(p) for p in parts] == [5, 5] and not set(parts[0]) & set(parts[1])
    assert sorted(parts[0] + parts[1]) == sorted(read_split(shard_dir, "val")["sample_id"])


def test_streams_row_groups(shard_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    reads: list[tuple[int, int]] = []
    real = pq.ParquetFile.read_row_group

    def spy(self, i, *a, **k):
        reads.append(i)
        return real(self, i, *a, **k)

    monkeypatch.setattr(pq.ParquetFile, "read_row_group", spy)
    ds = ShardDataset(shard_dir, "train", input_size=(62, 34), shuffle=True, seed=2, shuffle_window=2)
    assert len(ids(ds)) == 19
    assert len(reads) == len(ds._groups) == 6  # each row group read once, never a whole file


def _copy(shard_dir: Path, dest: Path) -> Path:
    shutil.copytree(shard_dir, dest)
    return dest


def test_truncated_or_corrupt_shard_names_the_file(shard_dir: Path, tmp_path: Path) -> None:
    d = _copy(shard_dir, tmp_path / "trunc")
    f = sorted((d / "train").glob("part-*.parquet"))[1]
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(InputError, match=f"{f.name}: size"):
        ShardDataset(d, "train")
    # Truncated to the size the manifest says: the footer is gone.
    man = shards_contract.read_manifest(d)
    man["files"]["train"][1]["bytes"] = f.stat().st_size
    (d / "manifest.json").write_text(__import__("json").dumps(man))
    with pytest.raises(InputError, match=f"{f.name}: footer"):
        ShardDataset(d, "train")

    d = _copy(shard_dir, tmp_path / "flip")
    f = sorted((d / "train").glob("part-*.parquet"))[0]
    raw = bytearray(f.read_bytes())
    mid = len(raw) // 3
    raw[mid : mid + 4000] = bytes(4000)  # same size, zeroed bytes inside the data pages
    f.write_bytes(bytes(raw))
    with pytest.raises(InputError, match=f"{f.name}: sha256"):
        ShardDataset(d, "train", verify="hash")
    ds = ShardDataset(d, "train", input_size=(62, 34))  # cheap checks pass; the pages do not
    with pytest.raises(Exception, match=f"{f.name}") as e:
        ids(DataLoader(ds, batch_size=1, num_workers=2, collate_fn=collate))
    assert "row group" in str(e.value)

    d = _copy(shard_dir, tmp_path / "gone")
    (d / "manifest.json").unlink()
    with pytest.raises(InputError, match="manifest.json: file: missing"):
        ShardDataset(d, "train")
    with pytest.raises(InputError, match="no 'test' split"):
        shards_contract.shard_files(shard_dir, "test")


@pytest.mark.parametrize("frame", ["image", "board"])
def test_target_rows_are_the_items_metadata_without_their_images(shard_dir: Path, frame: str) -> None:
    """ShardDataset.target_rows (the cell refit's rows): each row's target box, camera, joints and
    cell as the item of the same sample gives them, in file order; `rows` keeps its subset."""
    from core.crop import BoardRegion
    from tests.fixtures.project import PARAMS

    crop = BoardRegion.from_board(PARAMS["backgrounds"]["board"], 0.015) if frame == "board" else None
    subset = [7, 2, 11]
    for rows in (None, subset):
        ds = ShardDataset(shard_dir, "train", input_size=(248, 136), rows=rows, crop=crop)
        items = list(ds)  # no shuffle: the rows in file order (or in `rows`' order)
        got = ds.target_rows()
        assert len(got["joints"]) == len(items) == (19 if rows is None else 3)
        for key in ("target_box", "camera", "joints", "target_cell"):
            assert torch.equal(got[key], torch.stack([it[key] for it in items])), key
        assert got["background_id"] == [it["background_id"] for it in items]


def test_shards_of_another_format_are_refused_by_name(shard_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Shards written by an older pipeline.shards (here: this code reading one format further on)
    stop the loader with the file, its format and the command that rewrites them."""
    monkeypatch.setattr(shards_contract, "FORMAT_VERSION", shards_contract.FORMAT_VERSION + 1)
    first = sorted((shard_dir / "train").glob("part-*.parquet"))[0]
    with pytest.raises(
        InputError, match=rf"{first.name}: schema metadata: shards of format_version 3.*dvc repro shards"
    ):
        ShardDataset(shard_dir, "train")


def test_jittered_training_crops_move_the_camera_with_the_crop(shard_dir: Path) -> None:
    """train.crop_jitter: each item's crop box drawn from (seed, epoch, sample): its boxes and its
    camera are those of its own crop (the same map as without jitter, another box); every block
    stays inside; another epoch draws another crop, the same epoch the same; 0 is the plain crop."""
    from core.crop import BoardRegion, Crop, CropJitter
    from model.data import camera_vector
    from tests.fixtures.project import PARAMS

    region = BoardRegion.from_board(PARAMS["backgrounds"]["board"], 0.015)
    plain = list(ShardDataset(shard_dir, "train", input_size=(248, 136), crop=region))
    none = list(ShardDataset(shard_dir, "train", input_size=(248, 136), crop=region, crop_jitter=CropJitter(0.0, 0.0)))
    assert all(
        torch.equal(a["image"], b["image"]) and torch.equal(a["camera"], b["camera"]) for a, b in zip(plain, none)
    )
    ds = ShardDataset(shard_dir, "train", input_size=(248, 136), crop=region, crop_jitter=CropJitter(0.2, 0.1))
    first, again = list(ds), list(ds)
    ds.set_epoch(1)
    other = list(ds)
    assert all(torch.equal(a["crop"], b["crop"]) and torch.equal(a["image"], b["image"]) for a, b in zip(first, again))
    assert sum(not torch.equal(a["crop"], b["crop"]) for a, b in zip(first, other)) >= len(first) - 1
    assert sum(not torch.equal(a["crop"], b["crop"]) for a, b in zip(first, plain)) >= len(first) - 1
    for it, p in zip(first, plain):
        x0, y0, sx, sy = (float(v) for v in it["crop"])
        crop = Crop(x0, y0, sx, sy, (248, 136))
        full = ds.image_cameras[it["background_id"]]
        assert torch.allclose(it["camera"], torch.from_numpy(camera_vector(crop.camera(full))))
        x0p, y0p, sxp, syp = (float(v) for v in p["crop"])
        back = Crop(x0p, y0p, sxp, syp, (248, 136)).boxes_from_crop(p["boxes"].numpy())  # the blocks in the image
        assert np.abs(crop.boxes_to_crop(back) - it["boxes"].numpy()).max() < 1e-3
        assert (it["boxes"][:, :2] >= 0).all() and (it["boxes"][:, 2] <= 248).all() and (it["boxes"][:, 3] <= 136).all()
    with pytest.raises(ValueError, match="crop_jitter"):
        ShardDataset(shard_dir, "train", input_size=(248, 136), crop_jitter=CropJitter(0.1, 0.0))
