"""The built-in generator: physically valid, ETR-like, unambiguous, and the sample table."""

from __future__ import annotations

import copy
import dataclasses
from collections import Counter

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.blocks import COLOURS
from datagen.etr.generator import GeneratorParams, generate, write_treebank
from datagen.etr.samples import canonical_order
from datagen.etr.treebank import layout_faults, moved_block, read_treebank
from pipeline.etr import run
from pipeline.params.all_sections import load_all_params
from tests.fixtures.resolver import resolve

PARAMS = load_all_params()
GEN = GeneratorParams.from_params(PARAMS["etr"]["generator"])


@pytest.fixture(scope="module")
def treebank():
    return generate(GEN, int(PARAMS["seed"]))


@pytest.fixture(scope="module")
def stage(tmp_path_factory):
    return run(PARAMS, tmp_path_factory.mktemp("etr"))


small = st.builds(
    lambda layouts, chain, mean, decay, dead_ends, unused, seed: (
        dataclasses.replace(
            GEN,
            layouts=layouts,
            chain_length=chain,
            blocks_mean=mean,
            stack_height_decay=decay,
            fully_commented_scenes=2,
            dead_end_scenes=min(dead_ends, layouts // 3),
            unused_layouts=unused,
        ),
        seed,
    ),
    st.integers(3, 30),
    st.integers(2, 6),
    st.floats(2.0, 9.0),
    st.floats(0.2, 0.95),
    st.integers(0, 10),
    st.integers(0, 3),
    st.integers(0, 2**31 - 1),
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(small)
def test_generated_layouts_are_physical_and_survive_a_round_trip(tmp_path_factory, case):
    params, seed = case
    layouts, scenes, commands, comments = generate(params, seed)
    assert len({s.before for s in scenes}) == params.layouts
    assert len(layouts) == params.layouts + params.dead_end_scenes + params.unused_layouts
    for lay in layouts:
        assert layout_faults(lay.blocks) == [], lay
        assert max(b.z for b in lay.blocks) < params.max_height
    folder = tmp_path_factory.mktemp("tb")
    write_treebank(folder, layouts, scenes, commands, comments)
    tb = read_treebank(folder, discard_commented=False)
    used = {lid for s in scenes for lid in (s.before, s.after)}
    assert [(d.kind, d.id) for d in tb.discarded] == [("layout", str(l.id)) for l in layouts if l.id not in used]
    assert [tb.layouts[l.id] for l in layouts if l.id in used] == [l for l in layouts if l.id in used]
    assert [tb.scenes[s.id] for s in scenes] == scenes
    assert [tb.commands[c.id] for c in commands] == commands


def test_paper_counts(treebank):
    layouts, scenes, commands, comments = treebank
    assert len({s.before for s in scenes}) == 625 and len(commands) >= 3000
    assert len(scenes) == 1000 + GEN.dead_end_scenes
    by_id = {l.id: l for l in layouts}
    for s in scenes:
        index, why = moved_block(by_id[s.before], by_id[s.after])
        assert index is not None, why
    assert 0.02 < len(comments) / len(commands) < 0.08


def test_every_usable_command_singles_out_its_target(stage):
    layouts, commands = stage["layouts"], stage["commands"]
    blocks = {
        lid: list(g.sort_values("block_id")[["shape", "color", "x", "y", "z"]].itertuples(index=False, name=None))
        for lid, g in layouts.groupby("layout_id")
    }
    wrong = []
    needs_sentence = 0
    for c in commands.itertuples():
        found = resolve(c.text, blocks[c.layout_id])
        if found != [c.target_block_id]:
            wrong.append((c.command_id, c.text, found, c.target_block_id))
        t = blocks[c.layout_id][c.target_block_id]
        needs_sentence += sum(b[:2] == t[:2] for b in blocks[c.layout_id]) > 1
    assert not wrong, wrong[:5]
    # the grammar has to work for real: a good share of targets share shape and colour with others
    assert needs_sentence / len(commands) > 0.15


def test_language_variety(stage):
    words = Counter(w for t in stage["commands"].text for w in t.lower().rstrip(".").split(" "))
    for group in (
        ["pick", "take", "grab", "lift", "remove", "move"],
        ["turquoise", "purple", "pink", "grey"],
        ["block", "box", "brick", "pyramid", "prism", "triangle"],
        ["top", "beside", "left", "right", "corner", "edge", "closest", "farthest", "stack"],
    ):
        assert all(words[w] > 0 for w in group), {w: words[w] for w in group}


def test_class_mix_follows_the_paper(stage):
    layouts = stage["layouts"]
    counts = Counter(zip(layouts["shape"], layouts["color"]))
    cubes = sum(v for (s, _), v in counts.items() if s == "cube")
    prisms = sum(v for (s, _), v in counts.items() if s == "prism")
    assert 7 < cubes / prisms < 15
    want = np.array([w for _, _, w in GEN.class_weights])
    got = np.array([counts[(s, c)] for s, c, _ in GEN.class_weights])
    assert np.corrcoef(want, got)[0, 1] > 0.95
    assert set(layouts["color"]) == set(COLOURS)


def test_density_peaks_at_centre_and_corners(stage):
    layouts = stage["layouts"]
    grid = np.zeros((8, 8))
    np.add.at(grid, (layouts.x.to_numpy(), layouts.y.to_numpy()), 1)
    centre = grid[3:5, 3:5].mean()
    corners = np.mean([grid[0:2, 0:2].mean(), grid[0:2, 6:8].mean(), grid[6:8, 0:2].mean(), grid[6:8, 6:8].mean()])
    edges = np.mean([grid[0, 3:5].mean(), grid[7, 3:5].mean(), grid[3:5, 0].mean(), grid[3:5, 7].mean()])
    assert centre > 1.3 * edges and corners > 1.2 * edges
    assert 3 < grid.max() / grid.min() < 10  # the paper: about 5x densest vs sparsest


def test_stacks_and_prisms_on_top(stage):
    layouts = stage["layouts"]
    assert layouts.z.max() >= 3
    cells = {(r.layout_id, r.x, r.y, r.z): r.shape for r in layouts.itertuples()}
    assert not [k for k, s in cells.items() if s == "prism" and (k[0], k[1], k[2], k[3] + 1) in cells]


def test_commented_commands_are_discarded_and_listed(stage):
    d = stage["discarded"]
    assert (d.kind == "command").sum() > 50
    assert d[d.kind == "command"].reason.str.startswith("annotated as faulty").all()
    assert (
        (d.kind == "scene") & (d.reason == "no usable command left for this scene")
    ).sum() == GEN.fully_commented_scenes
    scenes = stage["scenes"]
    assert scenes.before_layout_id.nunique() == 625  # the sample layouts
    assert set(stage["layouts"].layout_id) == set(scenes.before_layout_id) | set(scenes.after_layout_id)


def test_sample_table(stage):
    s = stage["samples"]
    assert len(s) == 625 * 15 * 4
    assert list(s.columns) == [
        "sample_id",
        "layout_id",
        "background_id",
        "variant",
        "split",
        "target_block_id",
        "sentence",
    ]
    assert s.sample_id.is_unique
    assert not s.duplicated(["layout_id", "background_id", "variant"]).any()
    assert (s.split == "val").sum() == 625 * 3 * 4
    assert set(s[s.split == "val"].background_id) == set(PARAMS["backgrounds"]["val"])
    # a sample's target and sentence come from one of its layout's commands
    c = stage["commands"]
    pairs = set(zip(c.layout_id, c.target_block_id, c.text))
    assert all(p in pairs for p in zip(s.layout_id, s.target_block_id, s.sentence))
    # different samples of one layout may target different blocks
    assert (s.groupby("layout_id").target_block_id.nunique() > 1).sum() > 100


@pytest.mark.parametrize("n", [50, 51, 64, 100, 777])
def test_every_prefix_has_both_splits_and_all_variants(stage, n):
    head = stage["samples"].head(n)
    assert set(head.split) == {"train", "val"} and set(head.variant) == {0, 1, 2, 3}
    assert head.layout_id.nunique() == n if n <= 60 else True


def test_canonical_order_is_a_bijection():
    for n_layouts, n_bg in [(625, 15), (10, 16), (7, 3), (1, 1)]:
        order = canonical_order(n_layouts, n_bg)
        assert len({tuple(r) for r in order}) == n_layouts * n_bg * 4


def test_subset_is_the_prefix_of_the_full_table(stage, tmp_path):
    params = copy.deepcopy(PARAMS)
    params["subset"] = 50
    sub = run(params, tmp_path)["samples"]
    assert len(sub) == 50
    pd.testing.assert_frame_equal(sub, stage["samples"].head(50))
    assert (tmp_path / "samples.parquet").exists() and (tmp_path / "discarded.csv").exists()
    assert (tmp_path / "treebank" / "layouts.xml").exists()


def test_seed_changes_data_and_same_seed_repeats(stage):
    small = dataclasses.replace(GEN, layouts=20, dead_end_scenes=5)
    a, b, c = generate(small, 1), generate(small, 1), generate(small, 2)
    assert a == b and a[0] != c[0]
    with pytest.raises(ValueError, match="dead_end_scenes: made only 20 of 25: at most one per layout"):
        generate(dataclasses.replace(GEN, layouts=20), 1)


def test_the_treebank_takes_a_real_treebanks_structures(treebank, stage):
    """After-layouts that start no scene, scenes sharing a before-layout, layouts in no scene: the
    reader keeps the first (a kept scene needs it), counts only start layouts as sample layouts and
    discards the last with its reason."""
    layouts, scenes, commands, comments = treebank
    starts = Counter(s.before for s in scenes)
    in_scenes = {lid for s in scenes for lid in (s.before, s.after)}
    dead_ends = {s.after for s in scenes} - set(starts)
    unused = {l.id for l in layouts} - in_scenes
    assert len(dead_ends) == GEN.dead_end_scenes > 0
    assert len(unused) == GEN.unused_layouts > 0
    assert sum(n >= 2 for n in starts.values()) > 0
    kept = set(stage["layouts"].layout_id)
    assert set(stage["samples"].layout_id) <= set(starts) and not set(stage["samples"].layout_id) & dead_ends
    assert dead_ends & kept  # dead-end after-layouts of kept scenes stay readable
    d = stage["discarded"]
    assert {str(i) for i in unused} <= set(d[d.kind == "layout"].id)
