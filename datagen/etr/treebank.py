"""The ETR treebank's XML format (specs/etr-format.md): a strict reader that validates every item,
and the writer the built-in generator uses.

Structural faults (a missing file, malformed XML, a zip without layouts.xml, a wrong root element)
raise `InputError`. Item faults (a bad block, a scene pointing nowhere, ...) discard that item and
record a `Discard` with the reason; nothing is dropped silently. A layout is kept while a kept
scene needs it (as its before or its after layout); only before layouts start samples.
"""

from __future__ import annotations

import io
import re
import zipfile
import zlib
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from xml.etree import ElementTree as ET

from core.blocks import COLOURS, SHAPES
from core.errors import InputError, quote

REQUIRED_FILES = ("layouts.xml", "scenes.xml", "commands.xml")
OPTIONAL_FILES = ("comments.xml",)
BOARD_CELLS = 8
POSITION_RE = re.compile(r"-?[0-9]+ -?[0-9]+ -?[0-9]+")  # whole text (fullmatch), ASCII digits
ID_RANGE = (-(2**63), 2**63)  # ids are stored as int64


@dataclass(frozen=True)
class Block:
    shape: str  # ETR's name: cube | prism
    color: str  # one of blocks.COLOURS, lower case
    x: int
    y: int
    z: int

    @property
    def cell(self) -> tuple[int, int, int]:
        return (self.x, self.y, self.z)


@dataclass(frozen=True)
class Layout:
    id: int
    blocks: tuple[Block, ...]  # ETR block order; a block's index is its block_id


@dataclass(frozen=True)
class Scene:
    id: int
    before: int
    after: int


@dataclass(frozen=True)
class Command:
    id: int
    scene_id: int
    text: str


@dataclass(frozen=True)
class Discard:
    kind: str  # layout | scene | command
    id: str
    file: str
    reason: str


@dataclass
class Treebank:
    """Everything the reader accepted, plus what it discarded and why."""

    layouts: dict[int, Layout] = field(default_factory=dict)
    scenes: dict[int, Scene] = field(default_factory=dict)
    commands: dict[int, Command] = field(default_factory=dict)
    comments: dict[int, str] = field(default_factory=dict)  # command id -> annotation
    discarded: list[Discard] = field(default_factory=list)

    def start_layouts(self) -> list[int]:
        """Ids of the layouts that start a kept scene (the layouts of the samples), sorted."""
        return sorted({s.before for s in self.scenes.values()})


# Longer "words" are not words (a pasted blob, a missing space): the command is discarded with
# its reason rather than putting the blob into the vocabulary. The generator's longest is 10.
MAX_WORD_CHARS = 32


# ---------------------------------------------------------------------------------------------
# Validation of one layout (also used by the generator's tests)


def layout_faults(blocks: Iterable[Block]) -> list[str]:
    """Physical faults of a layout: empty list when every block is on the board, rests on the
    board or on a cube, and no two blocks share a cell."""
    faults: list[str] = []
    cells: dict[tuple[int, int, int], Block] = {}
    for i, b in enumerate(blocks):
        if not all(0 <= v < BOARD_CELLS for v in b.cell):
            faults.append(f"block {i} at {b.x} {b.y} {b.z} is off the board (0..{BOARD_CELLS - 1})")
            continue
        if b.cell in cells:
            faults.append(f"block {i} shares cell {b.x} {b.y} {b.z} with another block")
            continue
        cells[b.cell] = b
    for i, b in enumerate(blocks):
        if b.z == 0 or not all(0 <= v < BOARD_CELLS for v in b.cell):
            continue
        below = cells.get((b.x, b.y, b.z - 1))
        if below is None:
            faults.append(f"block {i} at {b.x} {b.y} {b.z} is floating (nothing below it)")
        elif below.shape == "prism":
            faults.append(f"block {i} at {b.x} {b.y} {b.z} rests on a prism")
    return faults


def moved_block(before: Layout, after: Layout) -> tuple[int | None, str]:
    """Index (in `before`) of the one block that moves between the two layouts, or None and why."""
    key = lambda b: (b.shape, b.color, b.x, b.y, b.z)
    left = Counter(map(key, before.blocks)) - Counter(map(key, after.blocks))
    right = Counter(map(key, after.blocks)) - Counter(map(key, before.blocks))
    n_left, n_right = sum(left.values()), sum(right.values())
    if n_left == 0 and n_right == 0:
        return None, "before and after layouts are identical: no block moved"
    if n_left != 1 or n_right != 1:
        return None, (
            f"before and after layouts differ by more than one moved block "
            f"({n_left} block(s) gone, {n_right} block(s) new)"
        )
    (gone,), (new,) = left, right
    if gone[:2] != new[:2]:
        return None, (
            f"the block that disappears ({gone[1]} {gone[0]}) is not the one that appears ({new[1]} {new[0]})"
        )
    index = next(i for i, b in enumerate(before.blocks) if key(b) == gone)
    return index, ""


def moved_to(before: Layout, after: Layout) -> Block:
    """The moved block as it stands in `after` (a layout may list its blocks in another order)."""
    key = lambda b: (b.shape, b.color, b.x, b.y, b.z)
    new = Counter(map(key, after.blocks)) - Counter(map(key, before.blocks))
    if sum(new.values()) != 1:
        raise ValueError(f"layouts {before.id} and {after.id} do not differ by one moved block")
    (cell,) = new
    return next(b for b in after.blocks if key(b) == cell)


# ---------------------------------------------------------------------------------------------
# Reading


class _Source:
    """A treebank folder or zip: finds the XML files by name (in any sub-folder of a zip)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise InputError(self.path, "treebank", "no such file or folder")
        self._zip_names: dict[str, str] = {}
        if self.path.is_file():
            if not zipfile.is_zipfile(self.path):
                raise InputError(self.path, "treebank", "not a folder and not a zip archive")
            try:
                zf = zipfile.ZipFile(self.path)
            except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
                raise InputError(self.path, "treebank", f"unreadable zip archive: {e}") from None
            with zf:
                for name in zf.namelist():
                    base = name.rsplit("/", 1)[-1]
                    if base in REQUIRED_FILES + OPTIONAL_FILES:
                        if base in self._zip_names:
                            raise InputError(
                                self.path, base, f"found twice in the archive ({self._zip_names[base]} and {name})"
                            )
                        self._zip_names[base] = name

    def label(self, name: str) -> str:
        if self.path.is_dir():
            return str(self.path / name)
        return f"{self.path}!{self._zip_names.get(name, name)}"

    def has(self, name: str) -> bool:
        if self.path.is_dir():
            return (self.path / name).is_file()
        return name in self._zip_names

    def read(self, name: str) -> bytes:
        if not self.has(name):
            kind = "folder" if self.path.is_dir() else "zip archive"
            raise InputError(self.label(name), name, f"missing from the treebank {kind} {self.path}")
        if self.path.is_dir():
            try:
                return (self.path / name).read_bytes()
            except OSError as e:
                raise InputError(self.label(name), name, f"cannot be read: {e}") from None
        try:
            with zipfile.ZipFile(self.path) as zf:
                return zf.read(self._zip_names[name])
        # a damaged member fails with any of these (CRC, deflate stream, truncation, encryption;
        # an unsupported compression method raises a subclass of RuntimeError)
        except (zipfile.BadZipFile, zlib.error, OSError, EOFError, RuntimeError, ValueError) as e:
            raise InputError(self.label(name), name, f"cannot be read from the archive: {e}") from None


def _parse(src: _Source, name: str, root_tag: str) -> ET.Element:
    data = src.read(name)
    try:
        root = ET.parse(io.BytesIO(data)).getroot()
    except ET.ParseError as e:
        line, col = e.position
        raise InputError(
            src.label(name),
            f"line {line}, column {col}",
            f"malformed or truncated XML ({e.msg if hasattr(e, 'msg') else e})",
        ) from None
    except (ValueError, LookupError) as e:  # e.g. an encoding Python cannot decode
        raise InputError(src.label(name), "XML declaration", f"cannot be decoded: {e}") from None
    if root.tag != root_tag:
        raise InputError(src.label(name), f"<{root.tag}>", f"root element must be <{root_tag}>")
    return root


def _int_attr(el: ET.Element, attr: str) -> int:
    text = el.get(attr)
    if text is None:
        raise ValueError(f"missing attribute {attr!r}")
    try:
        value = int(text.strip())
    except ValueError:
        raise ValueError(f"attribute {attr}={text[:40]!r} is not an integer") from None
    if not ID_RANGE[0] <= value < ID_RANGE[1]:
        raise ValueError(f"attribute {attr}={text[:40]!r} is out of range (64-bit integer)")
    return value


def parse_position(text: str | None) -> tuple[int, int, int]:
    """`"x y z"`: three integers separated by single spaces, as the reference reader demands."""
    if text is None:
        raise ValueError("missing attribute 'position'")
    if not POSITION_RE.fullmatch(text):
        raise ValueError(f"position {text!r} is not three integers separated by single spaces")
    x, y, z = (int(v) for v in text.split(" "))
    return x, y, z


def _parse_block(el: ET.Element) -> Block:
    if el.tag not in SHAPES:
        raise ValueError(f"unknown shape <{el.tag}> (expected {' or '.join(SHAPES)})")
    colour = (el.get("color") or "").strip().lower()
    if colour not in COLOURS:
        raise ValueError(f"unknown colour {el.get('color')!r} (expected one of {', '.join(COLOURS)})")
    x, y, z = parse_position(el.get("position"))
    return Block(el.tag, colour, x, y, z)


def _read_layouts(src: _Source, tb: Treebank) -> None:
    file = src.label("layouts.xml")
    for n, el in enumerate(_parse(src, "layouts.xml", "layouts").iter("layout")):
        ident = el.get("id", f"#{n + 1} (no id)")
        try:
            lid = _int_attr(el, "id")
            if lid in tb.layouts:
                raise ValueError(f"duplicate layout id {lid}")
            shapes = el.find("shapes")
            elements = list(shapes) if shapes is not None else []
            blocks = []
            for i, child in enumerate(elements):
                try:
                    blocks.append(_parse_block(child))
                except ValueError as e:
                    raise ValueError(f"block {i}: {e}") from None
            faults = layout_faults(blocks)
            if faults:
                raise ValueError("; ".join(faults))
        except ValueError as e:
            tb.discarded.append(Discard("layout", ident, file, str(e)))
            continue
        tb.layouts[lid] = Layout(lid, tuple(blocks))


def _read_scenes(src: _Source, tb: Treebank, dropped_layouts: set[str]) -> None:
    file = src.label("scenes.xml")
    for n, el in enumerate(_parse(src, "scenes.xml", "scenes").iter("scene")):
        ident = el.get("id", f"#{n + 1} (no id)")
        try:
            sid = _int_attr(el, "id")
            if sid in tb.scenes:
                raise ValueError(f"duplicate scene id {sid}")
            ends = {}
            for end in ("before", "after"):
                child = el.find(end)
                if child is None:
                    raise ValueError(f"missing <{end}> element")
                lid = _int_attr(child, "layoutId")
                if lid not in tb.layouts:
                    state = "was discarded" if str(lid) in dropped_layouts else "does not exist"
                    raise ValueError(f"{end} layout {lid} {state}")
                ends[end] = lid
            _, why = moved_block(tb.layouts[ends["before"]], tb.layouts[ends["after"]])
            if why:
                raise ValueError(why)
        except ValueError as e:
            tb.discarded.append(Discard("scene", ident, file, str(e)))
            continue
        tb.scenes[sid] = Scene(sid, ends["before"], ends["after"])


def _read_commands(src: _Source, tb: Treebank, dropped_scenes: set[str], max_words: int | None = None) -> None:
    file = src.label("commands.xml")
    for n, el in enumerate(_parse(src, "commands.xml", "commands").iter("command")):
        ident = el.get("id", f"#{n + 1} (no id)")
        try:
            cid = _int_attr(el, "id")
            if cid in tb.commands:
                raise ValueError(f"duplicate command id {cid}")
            sid = _int_attr(el, "sceneId")
            if sid not in tb.scenes:
                state = "was discarded" if str(sid) in dropped_scenes else "does not exist"
                raise ValueError(f"scene {sid} {state}")
            text = " ".join((el.get("text") or "").split())
            if not text:
                raise ValueError("empty command text")
            if max_words and len(text.split()) > max_words:
                raise ValueError(f"{len(text.split())} words, more than etr.max_words = {max_words}: {quote(text)}")
            longest = max(text.split(), key=len)
            if len(longest) > MAX_WORD_CHARS:
                raise ValueError(
                    f"a word of {len(longest):,} characters, more than the {MAX_WORD_CHARS} a word may have: "
                    f"{quote(longest, 40)}"
                )
        except ValueError as e:
            tb.discarded.append(Discard("command", ident, file, str(e)))
            continue
        tb.commands[cid] = Command(cid, sid, text)


def _read_comments(src: _Source, tb: Treebank) -> None:
    if not src.has("comments.xml"):
        return
    file = src.label("comments.xml")
    for n, el in enumerate(_parse(src, "comments.xml", "comments").iter("command")):
        try:
            cid = _int_attr(el, "id")
        except ValueError as e:
            raise InputError(file, f"<command> #{n + 1}", str(e)) from e
        tb.comments[cid] = (el.get("comment") or "").strip() or "(no comment text)"


def read_treebank(path: str | Path, discard_commented: bool = True, max_words: int | None = None) -> Treebank:
    """Read and validate a treebank folder or zip. The result holds only usable items: commands
    not annotated as faulty (if `discard_commented`) and of at most `max_words` words (split on
    whitespace, as the model counts them; None or 0: any length), scenes with at least one such
    command, and the layouts of those scenes (before and after; `Treebank.start_layouts` are the
    before ones).
    Everything else is in `discarded`."""
    src = _Source(path)
    for name in REQUIRED_FILES:
        if not src.has(name):
            src.read(name)  # raises the InputError that names the missing file
    tb = Treebank()
    _read_layouts(src, tb)
    _read_scenes(src, tb, {d.id for d in tb.discarded if d.kind == "layout"})
    _read_commands(src, tb, {d.id for d in tb.discarded if d.kind == "scene"}, max_words)
    _read_comments(src, tb)

    if discard_commented:
        file = src.label("comments.xml")
        for cid in sorted(set(tb.comments) & set(tb.commands)):
            tb.discarded.append(
                Discard("command", str(cid), file, f"annotated as faulty in comments.xml: {tb.comments[cid]}")
            )
            del tb.commands[cid]

    used_scenes = {c.scene_id for c in tb.commands.values()}
    for sid in sorted(set(tb.scenes) - used_scenes):
        tb.discarded.append(
            Discard("scene", str(sid), src.label("scenes.xml"), "no usable command left for this scene")
        )
        del tb.scenes[sid]
    needed = {lid for s in tb.scenes.values() for lid in (s.before, s.after)}
    for lid in sorted(set(tb.layouts) - needed):
        tb.discarded.append(
            Discard(
                "layout",
                str(lid),
                src.label("layouts.xml"),
                "neither the before nor the after layout of any scene with a usable command",
            )
        )
        del tb.layouts[lid]
    return tb
