"""Issue 20: a checkpoint carries the SHA-256 of its tensors, checked on load; a damaged file
(64 flipped bytes in the middle, as the issue did) is refused with one line naming it."""

from __future__ import annotations

import pytest
import torch

from core.errors import InputError
from model.checkpoint import CHECKSUM_KEY, load, read_record, save_model, tensor_checksum
from model.network import build_model
from model.training.state import read_state
from model.vocab import Tokenizer
from tests.fixtures.project import tiny_config

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    torch.manual_seed(0)
    tok = Tokenizer.build(["pick up the red cube"])
    cfg = tiny_config(input_size=(248, 136), vocab_size=len(tok), max_tokens=8, fpn_channels=32)
    path = tmp_path_factory.mktemp("model") / "model.pt"
    save_model(path, build_model(cfg).eval(), cfg, tok, step=1)
    return path


def _flip_middle(src, dst, n=64):
    b = bytearray(src.read_bytes())
    m = len(b) // 2
    b[m : m + n] = bytes(x ^ 0xFF for x in b[m : m + n])
    dst.write_bytes(bytes(b))


def test_saved_checksum_matches_its_tensors(saved):
    record = read_record(saved)
    assert record[CHECKSUM_KEY] == tensor_checksum(record["model"]) and len(record[CHECKSUM_KEY]) == 64
    load(saved)


def test_64_flipped_bytes_are_refused_naming_the_file(saved, tmp_path):
    bad = tmp_path / "model.pt"
    _flip_middle(saved, bad)
    with pytest.raises(InputError) as e:
        load(tmp_path)
    msg = str(e.value)
    assert msg.startswith(f"{bad}: ") and "\n" not in msg
    assert "damaged" in msg or "cannot read" in msg


def test_a_changed_weight_is_refused(saved, tmp_path):
    record = read_record(saved)
    name = next(iter(record["model"]))
    record["model"][name] = record["model"][name] + 1
    bad = tmp_path / "model.pt"
    torch.save(record, bad)  # the old checksum kept
    with pytest.raises(InputError, match=rf"{CHECKSUM_KEY}: the tensors' SHA-256 is .* the file is damaged"):
        load(bad)
    del record[CHECKSUM_KEY]
    torch.save(record, bad)
    with pytest.raises(InputError, match=rf"{CHECKSUM_KEY}: missing"):
        load(bad)


def test_resume_state_checked_too(saved, tmp_path):
    from model.training import state as st

    record = read_record(saved)
    record = {"format": st.STATE_FORMAT, "model": record["model"], CHECKSUM_KEY: "0" * 64}
    path = tmp_path / "state.pt"
    torch.save(record, path)
    with pytest.raises(InputError, match="the file is damaged"):
        read_state(path)


@pytest.mark.parametrize(
    ("content", "reason"), [(b"", "the file is empty"), (b"# a README\n", "not a file that torch.save wrote")]
)
def test_a_file_that_is_no_checkpoint_is_named_so(tmp_path, content, reason):
    bad = tmp_path / "model.pt"
    bad.write_bytes(content)
    with pytest.raises(InputError) as e:
        load(tmp_path)
    assert str(e.value) == f"{bad}: checkpoint: not a checkpoint: {reason}"
