"""The `etr` stage on hand-written treebanks in the real ETR format (not the generator's): scenes
whose after-layouts start no scene, scenes that share a before-layout, layouts in no scene, an
after-layout that lists its blocks in another order; the folder and the zip route; the message
when nothing usable is left; and mutated treebanks, which must end in a table or an InputError."""

from __future__ import annotations

import re
import struct
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import pandas as pd
import pytest
import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from core.errors import InputError
from datagen.etr.treebank import read_treebank
from pipeline.etr import run
from tests.fixtures.pipeline_repo import stage_args
from tests.fixtures.project import PARAMS, merged

LAYOUTS = """<?xml version="1.0" encoding="UTF-8"?>
<layouts>
  <layout id="1">
    <gripper position="0 0 7" open="true"/>
    <shapes>
      <cube color="red" position="0 0 0"/>
      <cube color="blue" position="1 1 0"/>
      <prism color="green" position="2 2 0"/>
    </shapes>
  </layout>
  <layout id="2">
    <shapes>
      <cube color="red" position="5 5 0"/>
      <cube color="blue" position="1 1 0"/>
      <prism color="green" position="2 2 0"/>
    </shapes>
  </layout>
  <layout id="3">
    <shapes>
      <cube color="yellow" position="4 4 0"/>
      <cube color="white" position="4 4 1"/>
    </shapes>
  </layout>
  <layout id="4">
    <shapes>
      <cube color="white" position="7 0 0"/>
      <cube color="yellow" position="4 4 0"/>
    </shapes>
  </layout>
  <layout id="5">
    <shapes>
      <cube color="gray" position="3 3 0"/>
    </shapes>
  </layout>
  <layout id="6">
    <shapes>
      <cube color="red" position="0 0 0"/>
      <cube color="blue" position="1 1 0"/>
      <prism color="green" position="1 1 1"/>
    </shapes>
  </layout>
  <layout id="7">
    <shapes>
      <cube color="yellow" position="4 4 0"/>
      <cube color="white" position="2 2 0"/>
    </shapes>
  </layout>
  <layout id="8">
    <shapes>
      <cube color="yellow" position="4 4 0"/>
      <cube color="white" position="0 7 0"/>
    </shapes>
  </layout>
</layouts>
"""
# 10 and 12 share before-layout 1; the after-layouts 2, 4 and 6 start no scene; layout 4 lists the
# moved block first; 13's only commands are annotated, 14 has none; layout 5 is in no scene.
SCENES = """<?xml version="1.0" encoding="UTF-8"?>
<scenes>
  <scene id="10"><before layoutId="1"/><after layoutId="2"/></scene>
  <scene id="11"><before layoutId="3"/><after layoutId="4"/></scene>
  <scene id="12"><before layoutId="1"/><after layoutId="6"/></scene>
  <scene id="13"><before layoutId="7"/><after layoutId="4"/></scene>
  <scene id="14"><before layoutId="3"/><after layoutId="8"/></scene>
</scenes>
"""
COMMANDS = """<?xml version="1.0" encoding="UTF-8"?>
<commands>
  <command id="100" sceneId="10" text="take the red cube"/>
  <command id="101" sceneId="10" text="pick up the red block in the corner"/>
  <command id="102" sceneId="12" text="put the green pyramid on the blue cube"/>
  <command id="103" sceneId="11" text="lift the white cube off the yellow one"/>
  <command id="104" sceneId="13" text="take the white cube"/>
  <command id="105" sceneId="11" text="move the white box"/>
</commands>
"""
COMMENTS = """<?xml version="1.0" encoding="UTF-8"?>
<comments>
  <command id="104" comment="Does not match the scene"/>
  <command id="105" comment="Ambiguous reference"/>
</comments>
"""
FILES = {"layouts.xml": LAYOUTS, "scenes.xml": SCENES, "commands.xml": COMMANDS, "comments.xml": COMMENTS}
BACKGROUNDS = ["bgA", "bgB", "bgC"]
NOT_IN_A_SCENE = "neither the before nor the after layout of any scene with a usable command"


def write_source(root: Path, files: dict[str, str | bytes], route: str) -> Path:
    """The treebank as a folder, or as a zip whose files sit in a sub-folder (as archives do)."""
    data = {k: v.encode() if isinstance(v, str) else v for k, v in files.items()}
    if route == "folder":
        folder = root / "etr"
        folder.mkdir(parents=True)
        for name, b in data.items():
            (folder / name).write_bytes(b)
        return folder
    archive = root / "etr.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, b in data.items():
            zf.writestr(f"etr-v1/{name}", b)
    return archive


def params_for(source: Path, **etr) -> dict:
    return {
        "seed": 3,
        "subset": 0,
        "etr": {"source": str(source), "discard_commented": True, "max_words": 0, **etr},
        "backgrounds": {"ids": BACKGROUNDS, "val": ["bgC"]},
    }


@pytest.fixture(params=["folder", "zip"])
def route(request) -> str:
    return request.param


@pytest.fixture
def stage(tmp_path, route):
    out = tmp_path / "out"
    return run(params_for(write_source(tmp_path, FILES, route)), out), out


def test_kept_layouts_include_after_layouts_that_start_no_scene(tmp_path, route):
    tb = read_treebank(write_source(tmp_path, FILES, route))
    assert sorted(tb.layouts) == [1, 2, 3, 4, 6]
    assert tb.start_layouts() == [1, 3]
    assert sorted(tb.scenes) == [10, 11, 12]
    assert sorted(tb.commands) == [100, 101, 102, 103]


def test_tables_targets_and_destinations(stage):
    tables, out = stage
    layouts = tables["layouts"]
    assert sorted(layouts.layout_id.unique()) == [1, 2, 3, 4, 6]
    lay4 = layouts[layouts.layout_id == 4].sort_values("block_id")
    assert list(lay4.color) == ["white", "yellow"]  # the reader keeps each layout's own block order
    scenes = tables["scenes"].set_index("scene_id")
    assert scenes.loc[
        [10, 11, 12], ["before_layout_id", "after_layout_id", "target_block_id", "to_x", "to_y", "to_z"]
    ].values.tolist() == [
        [1, 2, 0, 5, 5, 0],  # the red cube to the far square
        [3, 4, 1, 7, 0, 0],  # the white cube (block 1 of layout 3) to 7 0 0, listed first in 4
        [1, 6, 2, 1, 1, 1],  # the green prism onto the blue cube: the same start, another target
    ]
    commands = tables["commands"]
    assert commands[["command_id", "scene_id", "layout_id", "target_block_id"]].values.tolist() == [
        [100, 10, 1, 0],
        [101, 10, 1, 0],
        [102, 12, 1, 2],
        [103, 11, 3, 1],
    ]
    for name in ("layouts", "scenes", "commands", "samples"):
        pd.testing.assert_frame_equal(pd.read_parquet(out / f"{name}.parquet"), tables[name], check_dtype=False)


def test_samples_use_only_layouts_that_start_a_scene(stage):
    tables, _ = stage
    s = tables["samples"]
    assert len(s) == 2 * len(BACKGROUNDS) * 4
    assert set(s.layout_id) == {1, 3}
    assert not s.duplicated(["layout_id", "background_id", "variant"]).any()
    assert set(s[s.split == "val"].background_id) == {"bgC"}
    c = tables["commands"]
    assert set(zip(s.layout_id, s.target_block_id, s.sentence)) <= set(zip(c.layout_id, c.target_block_id, c.text))
    assert set(s[s.layout_id == 1].target_block_id) <= {0, 2}
    assert set(s[s.layout_id == 3].target_block_id) == {1}


def test_discards_with_reasons(stage):
    tables, out = stage
    d = tables["discarded"]
    got = sorted(zip(d.kind, d.id, d.reason))
    assert got == sorted(
        [
            ("command", "104", "annotated as faulty in comments.xml: Does not match the scene"),
            ("command", "105", "annotated as faulty in comments.xml: Ambiguous reference"),
            ("scene", "13", "no usable command left for this scene"),
            ("scene", "14", "no usable command left for this scene"),
            ("layout", "5", NOT_IN_A_SCENE),
            ("layout", "7", NOT_IN_A_SCENE),
            ("layout", "8", NOT_IN_A_SCENE),
        ]
    )
    files = dict(zip(d.kind + d.id, d.file))
    assert files["layout5"].endswith("layouts.xml") and files["scene13"].endswith("scenes.xml")
    assert files["command104"].endswith("comments.xml")
    pd.testing.assert_frame_equal(pd.read_csv(out / "discarded.csv", dtype=str), d.astype(str))


# --- nothing usable left: the message says what was read and what was discarded, and why --------


def test_empty_commands_message_counts_the_discards(tmp_path, route):
    source = write_source(tmp_path, {**FILES, "commands.xml": "<commands/>"}, route)
    out = tmp_path / "out"
    with pytest.raises(InputError) as e:
        run(params_for(source), out)
    err = e.value
    assert err.file == str(source) and err.element == "commands"
    assert err.reason.startswith("no usable command left after discarding: read 8 layouts, 5 scenes, 0 commands")
    assert "5 scenes (5 x no usable command left for this scene)" in err.reason
    assert f"8 layouts (8 x {NOT_IN_A_SCENE})" in err.reason
    assert str(out / "discarded.csv") in err.reason
    assert len(pd.read_csv(out / "discarded.csv")) == 13  # every item is still listed


def test_all_commands_annotated_or_broken(tmp_path, route):
    comments = COMMENTS.replace(
        "</comments>",
        "".join(f'<command id="{i}" comment="Wrong colour {i}"/>' for i in (100, 101, 102)) + "</comments>",
    )
    commands = COMMANDS.replace('sceneId="11" text="lift', 'sceneId="99" text="lift')
    source = write_source(tmp_path, {**FILES, "comments.xml": comments, "commands.xml": commands}, route)
    with pytest.raises(InputError) as e:
        run(params_for(source), tmp_path / "out")
    reason = e.value.reason
    assert "read 8 layouts, 5 scenes, 6 commands" in reason
    assert "6 commands (5 x annotated as faulty in comments.xml; 1 x scene N does not exist)" in reason


def test_stage_exits_with_the_message_and_no_traceback(tmp_path):
    source = write_source(tmp_path, {**FILES, "commands.xml": "<commands/>"}, "folder")
    work = tmp_path / "work"
    work.mkdir()
    params = merged(PARAMS, params_for(source))  # the project's params.yaml, pointed at the treebank
    (work / "params.yaml").write_text(yaml.safe_dump(params))
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline.etr", *stage_args("etr")], cwd=work, capture_output=True, text=True
    )
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    assert re.search(
        r"\[etr\] .*etr: commands: no usable command left after discarding: read 8 layouts, "
        r"5 scenes, 0 commands; discarded 8 layouts .*, 5 scenes",
        proc.stderr,
    ), proc.stderr


# --- zips that are damaged inside -------------------------------------------------------------


def test_damaged_zip_member_is_an_input_error(tmp_path):
    archive = write_source(tmp_path, FILES, "zip")
    data = bytearray(archive.read_bytes())
    with zipfile.ZipFile(archive) as zf:
        info = zf.getinfo("etr-v1/scenes.xml")
    name_len, extra_len = struct.unpack("<HH", data[info.header_offset + 26 : info.header_offset + 30])
    start = info.header_offset + 30 + name_len + extra_len  # the member's compressed bytes
    for k in range(start, start + info.compress_size):
        data[k] ^= 0x5A
    archive.write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"etr\.zip!etr-v1/scenes\.xml: scenes\.xml: cannot be read from the archive"):
        read_treebank(archive)


def test_undecodable_encoding_is_an_input_error(tmp_path):
    bad = LAYOUTS.replace('encoding="UTF-8"', 'encoding="no-such-codec"')
    with pytest.raises(InputError, match=r"layouts\.xml: XML declaration: cannot be decoded"):
        read_treebank(write_source(tmp_path, {**FILES, "layouts.xml": bad}, "folder"))


def test_out_of_range_id_is_discarded(tmp_path):
    cmds = COMMANDS.replace('id="100"', f'id="{2**70}"')
    tb = read_treebank(write_source(tmp_path, {**FILES, "commands.xml": cmds}, "folder"))
    assert any(d.kind == "command" and "out of range" in d.reason for d in tb.discarded)


# --- property: any mutation of a treebank gives either tables or an InputError ---------------

VALUES = [
    "",
    " ",
    "0",
    "1",
    "2",
    "3",
    "4",
    "7",
    "8",
    "10",
    "11",
    "12",
    "13",
    "99",
    "-1",
    "x",
    "1.5",
    "1 1 0",
    "1 1 1",
    "4 4 2",
    "8 0 0",
    "0 0",
    "0  0 0",
    "Red",
    "WHITE",
    "orange",
    "١",
    "1_0",
    str(2**63),
    "&amp;",
    "&#0;",
    "&undefined;",
    '"',
    "<",
    "comment",
]
ATTR = re.compile(r'(\w+)="([^"]*)"')

mutation = st.one_of(
    st.tuples(st.just("value"), st.sampled_from(sorted(FILES)), st.integers(0, 200), st.sampled_from(VALUES)),
    st.tuples(
        st.just("tag"),
        st.sampled_from(sorted(FILES)),
        st.integers(0, 200),
        st.sampled_from(["cube", "prism", "pyramid", "layout", "scene", "command", "shapes", "before", "after", "x"]),
    ),
    st.tuples(st.just("drop_line"), st.sampled_from(sorted(FILES)), st.integers(0, 200)),
    st.tuples(st.just("dup_line"), st.sampled_from(sorted(FILES)), st.integers(0, 200)),
    st.tuples(
        st.just("bytes"),
        st.sampled_from(sorted(FILES)),
        st.integers(0, 10_000),
        st.integers(0, 8),
        st.binary(max_size=6),
    ),
    st.tuples(st.just("drop_file"), st.sampled_from(sorted(FILES))),
)


def mutate(files: dict[str, bytes], m: tuple) -> None:
    """Apply one mutation in place: an attribute value, a tag, a line, raw bytes or a whole file."""
    kind, name = m[0], m[1]
    if name not in files:
        return
    text = files[name]
    if kind == "value" or kind == "tag":
        spans = (
            [mm.span(2) for mm in ATTR.finditer(text.decode("utf-8", "replace"))]
            if kind == "value"
            else [mm.span(1) for mm in re.finditer(r"</?(\w+)", text.decode("utf-8", "replace"))]
        )
        if spans and text.isascii():
            a, b = spans[m[2] % len(spans)]
            files[name] = text[:a] + m[3].encode() + text[b:]
    elif kind in ("drop_line", "dup_line"):
        lines = text.split(b"\n")
        k = m[2] % len(lines)
        lines[k : k + 1] = [] if kind == "drop_line" else [lines[k], lines[k]]
        files[name] = b"\n".join(lines)
    elif kind == "bytes":
        at = m[2] % (len(text) + 1)
        files[name] = text[:at] + m[4] + text[at + m[3] :]
    elif kind == "drop_file":
        del files[name]


def check_tables(tables: dict[str, pd.DataFrame]) -> None:
    """What every successful run guarantees, whatever the input was."""
    lay = tables["layouts"]
    layout_ids = set(lay.layout_id)
    sc, cm, sm, d = tables["scenes"], tables["commands"], tables["samples"], tables["discarded"]
    assert set(sc.before_layout_id) | set(sc.after_layout_id) == layout_ids
    assert set(cm.scene_id) == set(sc.scene_id) and set(cm.layout_id) == set(sc.before_layout_id)
    assert set(sm.layout_id) == set(sc.before_layout_id)
    blocks = set(zip(lay.layout_id, lay.block_id))
    assert all((r.layout_id, r.target_block_id) in blocks for r in sm.itertuples())
    assert all(isinstance(v, str) and v for v in d.reason) and d.kind.isin(["layout", "scene", "command"]).all()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(mutation, min_size=1, max_size=4), st.sampled_from(["folder", "zip"]), st.booleans())
def test_mutated_treebanks_give_tables_or_an_input_error(mutations, route, discard_commented):
    files = {k: v.encode() for k, v in FILES.items()}
    for m in mutations:
        mutate(files, m)
    with tempfile.TemporaryDirectory() as tmp:
        source = write_source(Path(tmp), files, route)
        try:
            tables = run(params_for(source, discard_commented=discard_commented), Path(tmp) / "out")
        except InputError as e:
            assert e.file and e.element and e.reason
            event("InputError")
            return
        check_tables(tables)
        event(f"tables: {len(tables['samples'])} samples, {len(tables['discarded'])} discards")
