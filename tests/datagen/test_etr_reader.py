"""The ETR reader on hand-written treebanks in the real format: good input, then every bad input."""

from __future__ import annotations

import zipfile

import pytest

from core.errors import InputError
from datagen.etr.tables import treebank_tables
from datagen.etr.treebank import read_treebank
from tests.fixtures.treebank import COMMANDS, COMMENTS, LAYOUTS, SCENES, write_tree


def reasons(tb, kind: str) -> dict[str, str]:
    return {d.id: d.reason for d in tb.discarded if d.kind == kind}


def test_folder_is_read_with_targets_and_comment_discards(tmp_path):
    tb = read_treebank(write_tree(tmp_path / "etr"))
    # layout 19 is in no scene; command 9013 is annotated; everything else is kept
    assert sorted(tb.layouts) == [17, 18]
    assert [b.color for b in tb.layouts[17].blocks] == ["red", "green", "cyan", "blue"]  # case-insensitive
    assert sorted(tb.commands) == [9012, 9014]
    assert tb.commands[9014].text == "put the cyan pyramid on the green block"
    assert "Ambiguous reference" in reasons(tb, "command")["9013"]
    assert "neither the before nor the after layout" in reasons(tb, "layout")["19"]
    tables = treebank_tables(tb)
    scenes = tables["scenes"].set_index("scene_id")
    assert scenes.at[5, "target_block_id"] == 2 and (scenes.at[5, "to_x"], scenes.at[5, "to_z"]) == (0, 1)
    assert scenes.at[6, "target_block_id"] == 2  # the cyan prism moves back
    layouts = tables["layouts"]
    assert list(layouts.columns) == ["layout_id", "block_id", "shape", "color", "x", "y", "z"]
    assert len(layouts) == 8


def test_comments_kept_when_not_discarding(tmp_path):
    tb = read_treebank(write_tree(tmp_path / "etr"), discard_commented=False)
    assert sorted(tb.commands) == [9012, 9013, 9014]


def test_zip_with_subfolder_reads_the_same(tmp_path):
    folder = write_tree(tmp_path / "etr")
    archive = tmp_path / "etr.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for f in folder.iterdir():
            zf.write(f, f"treebank/{f.name}")
    a, b = read_treebank(folder), read_treebank(archive)
    assert a.layouts == b.layouts and a.scenes == b.scenes and a.commands == b.commands


def test_comments_file_is_optional(tmp_path):
    tb = read_treebank(write_tree(tmp_path / "etr", comments_xml=None))
    assert sorted(tb.commands) == [9012, 9013, 9014]


# --- structural faults stop the stage with the file, the element and the reason -------------


def test_missing_path(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_treebank(tmp_path / "nowhere")


def test_missing_commands_file(tmp_path):
    with pytest.raises(InputError, match=r"commands\.xml.*missing"):
        read_treebank(write_tree(tmp_path / "etr", commands_xml=None))


def test_zip_without_layouts(tmp_path):
    archive = tmp_path / "etr.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("scenes.xml", SCENES)
        zf.writestr("commands.xml", COMMANDS)
    with pytest.raises(InputError, match=r"layouts\.xml.*missing from the treebank zip"):
        read_treebank(archive)


def test_not_a_zip(tmp_path):
    f = tmp_path / "etr.zip"
    f.write_text("hello")
    with pytest.raises(InputError, match="not a folder and not a zip"):
        read_treebank(f)


def test_malformed_xml_names_file_and_line(tmp_path):
    bad = SCENES.replace('<after layoutId="18"/></scene>', '<after layoutId="18"></scene>')
    with pytest.raises(InputError) as e:
        read_treebank(write_tree(tmp_path / "etr", scenes_xml=bad))
    assert "scenes.xml" in e.value.file and "line 2" in e.value.element and "malformed" in e.value.reason


def test_truncated_xml(tmp_path):
    with pytest.raises(InputError, match=r"layouts\.xml: line \d+, column \d+: malformed or truncated"):
        read_treebank(write_tree(tmp_path / "etr", layouts_xml=LAYOUTS[: len(LAYOUTS) // 2]))


def test_wrong_root_element(tmp_path):
    with pytest.raises(InputError, match="root element must be <commands>"):
        read_treebank(write_tree(tmp_path / "etr", commands_xml="<orders/>"))


# --- item faults discard the item, with the reason ---------------------------------------


def _layouts_with(block_lines: str) -> str:
    """Layouts 17/18 as above plus layout 30 with the given blocks, and a scene 30->30' for it."""
    return LAYOUTS.replace("</layouts>", f'<layout id="30"><shapes>{block_lines}</shapes></layout>\n</layouts>')


@pytest.mark.parametrize(
    "blocks, reason",
    [
        ('<cube color="orange" position="1 1 0"/>', "unknown colour 'orange'"),
        ('<cylinder color="red" position="1 1 0"/>', "unknown shape <cylinder>"),
        ('<cube color="red" position="1 1"/>', "'1 1' is not three integers"),
        ('<cube color="red" position="1  1 0"/>', "'1  1 0' is not three integers"),
        ('<cube color="red" position="1 1 0.5"/>', "is not three integers"),
        ('<cube color="red" position=" 1 1 0"/>', "is not three integers"),
        ('<cube color="red"/>', "missing attribute 'position'"),
        ('<cube color="red" position="8 1 0"/>', "off the board"),
        ('<cube color="red" position="-1 1 0"/>', "off the board"),
        ('<cube color="red" position="1 1 2"/><cube color="red" position="1 1 0"/>', "floating"),
        ('<prism color="red" position="1 1 0"/><cube color="red" position="1 1 1"/>', "rests on a prism"),
        ('<cube color="red" position="1 1 0"/><cube color="blue" position="1 1 0"/>', "shares cell 1 1 0"),
    ],
)
def test_bad_block_discards_its_layout(tmp_path, blocks, reason):
    scenes = SCENES.replace(
        "</scenes>", '<scene id="30"><before layoutId="30"/><after layoutId="17"/></scene></scenes>'
    )
    cmds = COMMANDS.replace("</commands>", '<command id="1" sceneId="30" text="take it"/></commands>')
    tb = read_treebank(
        write_tree(tmp_path / "etr", layouts_xml=_layouts_with(blocks), scenes_xml=scenes, commands_xml=cmds)
    )
    assert reason in reasons(tb, "layout")["30"]
    assert reasons(tb, "scene")["30"] == "before layout 30 was discarded"
    assert reasons(tb, "command")["1"] == "scene 30 was discarded"
    assert sorted(tb.layouts) == [17, 18]  # the good ones survive


def test_scene_pointing_to_missing_layout(tmp_path):
    scenes = SCENES.replace("</scenes>", '<scene id="7"><before layoutId="17"/><after layoutId="99"/></scene></scenes>')
    tb = read_treebank(write_tree(tmp_path / "etr", scenes_xml=scenes))
    assert reasons(tb, "scene")["7"] == "after layout 99 does not exist"


def test_command_pointing_to_missing_scene(tmp_path):
    cmds = COMMANDS.replace("</commands>", '<command id="77" sceneId="404" text="take the red cube"/></commands>')
    tb = read_treebank(write_tree(tmp_path / "etr", commands_xml=cmds))
    assert reasons(tb, "command")["77"] == "scene 404 does not exist"


def test_scene_with_more_than_one_moved_block(tmp_path):
    layouts = LAYOUTS.replace(
        '<cube color="gray" position="7 7 0"/>',
        '<cube color="red" position="3 4 0"/><cube color="green" position="5 5 0"/>'
        '<prism color="cyan" position="6 6 0"/><cube color="blue" position="0 0 0"/>',
    )
    scenes = SCENES.replace("</scenes>", '<scene id="8"><before layoutId="17"/><after layoutId="19"/></scene></scenes>')
    cmds = COMMANDS.replace("</commands>", '<command id="80" sceneId="8" text="take the cyan pyramid"/></commands>')
    tb = read_treebank(write_tree(tmp_path / "etr", layouts_xml=layouts, scenes_xml=scenes, commands_xml=cmds))
    assert "more than one moved block" in reasons(tb, "scene")["8"]
    assert reasons(tb, "command")["80"] == "scene 8 was discarded"


def test_scene_where_nothing_moves(tmp_path):
    scenes = SCENES.replace("</scenes>", '<scene id="9"><before layoutId="17"/><after layoutId="17"/></scene></scenes>')
    tb = read_treebank(write_tree(tmp_path / "etr", scenes_xml=scenes))
    assert "no block moved" in reasons(tb, "scene")["9"]


def test_scene_whose_commands_are_all_annotated(tmp_path):
    comments = COMMENTS.replace("</comments>", '<command id="9014" comment="Wrong colour"/></comments>')
    tb = read_treebank(write_tree(tmp_path / "etr", comments_xml=comments))
    assert reasons(tb, "scene")["6"] == "no usable command left for this scene"
    assert sorted(tb.scenes) == [5]
    # layout 18 now starts no usable scene, but scene 5 still ends in it: it stays, samples don't use it
    assert "18" not in reasons(tb, "layout") and sorted(tb.layouts) == [17, 18]
    assert tb.start_layouts() == [17]
    tables = treebank_tables(tb)
    assert tables["scenes"].set_index("scene_id").at[5, "after_layout_id"] == 18
    assert set(tables["commands"].layout_id) == {17}


def test_empty_command_text_and_bad_ids(tmp_path):
    cmds = COMMANDS.replace(
        "</commands>",
        '<command id="50" sceneId="5" text="  "/>'
        '<command id="x1" sceneId="5" text="take the cyan pyramid"/></commands>',
    )
    tb = read_treebank(write_tree(tmp_path / "etr", commands_xml=cmds))
    assert reasons(tb, "command")["50"] == "empty command text"
    assert "not an integer" in reasons(tb, "command")["x1"]
