"""Issue 20, silent inputs of `etr`: a word longer than MAX_WORD_CHARS discards its command with
the reason; `subset` above the number of samples is an error naming the value and the limit."""

from __future__ import annotations

import pandas as pd
import pytest

from core.errors import InputError
from datagen.etr.samples import build_samples
from datagen.etr.treebank import MAX_WORD_CHARS, read_treebank
from tests.fixtures.treebank import COMMANDS, write_tree


def test_a_word_longer_than_the_limit_discards_its_command(tmp_path):
    blob = "x" * 5000
    ok = "y" * MAX_WORD_CHARS
    cmds = COMMANDS.replace(
        "</commands>",
        f'<command id="60" sceneId="5" text="{blob}"/><command id="61" sceneId="5" text="take {ok}"/></commands>',
    )
    tb = read_treebank(write_tree(tmp_path / "etr", commands_xml=cmds))
    reasons = {d.id: d.reason for d in tb.discarded if d.kind == "command"}
    assert reasons["60"].startswith(f"a word of 5,000 characters, more than the {MAX_WORD_CHARS} a word may have: 'xxx")
    assert len(reasons["60"]) < 200
    assert 60 not in tb.commands and 61 in tb.commands  # exactly the limit is kept


def _commands(n_layouts: int) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "layout_id": range(n_layouts),
            "command_id": range(n_layouts),
            "target_block_id": [0] * n_layouts,
            "text": ["take the red cube"] * n_layouts,
        }
    )


def test_subset_above_the_number_of_samples_is_an_error_naming_both():
    commands = _commands(5)  # 5 layouts x 3 backgrounds x 4 variants = 60 samples
    assert len(build_samples(commands, ["a", "b", "c"], ["c"], 0, 60)) == 60
    assert len(build_samples(commands, ["a", "b", "c"], ["c"], 0, 0)) == 60
    with pytest.raises(InputError, match=r"params.yaml: subset: 61 is more than the 60 samples there are \(5 layouts"):
        build_samples(commands, ["a", "b", "c"], ["c"], 0, 61)
    with pytest.raises(InputError, match=r"subset: 100,000 is more than the 60 samples"):
        build_samples(commands, ["a", "b", "c"], ["c"], 0, 100_000)
