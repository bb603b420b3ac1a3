"""Commands in the style of ETR's crowd-sourced language, generated from a layout and a target.

A command is a verb phrase around a referring expression for the target: its colour and shape
(with synonyms) plus, whenever other blocks share them, spatial qualifiers and superlatives chosen
so that exactly one block of the layout fits. Semantics (all from the robot's seat; grid x grows to
the robot's left, grid y towards the robot, z up; see core/board.py):

- "on top of / sitting on / resting on R": R directly below; "under / below / beneath /
  supporting R": R directly above; R ranges over all blocks of its description (existential).
- "on top of the C1 and C2 stack": top of its stack, the blocks below having exactly colours {C1, C2}.
- "on the table / on the board": level 0. "at the top of a stack": level > 0, nothing above.
  "at the bottom of a stack": level 0, something above. "in the stack of N blocks": stack height N.
- "next to / beside R": R in a 4-neighbour cell at the same level.
- "to the left of R" / "to the right of R": same grid row (y) as R, further left (larger x) /
  right (smaller x).
- "in the near|far left|right corner": the corner cell; "at the left|right|near|far edge": x = 7 |
  x = 0 | y = 7 | y = 0 (near = the robot's side).
- superlatives, applied after the other qualifiers: leftmost (max x), rightmost (min x), highest /
  topmost (max z), lowest (min z), "closest to you / nearest to the robot" (max y), "farthest from
  you / furthest from the robot" (min y).
The independent resolver in tests/fixtures/resolver.py implements these semantics from the text alone.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import combinations

import numpy as np

from core.blocks import COLOUR_WORDS, SHAPE_WORDS
from datagen.etr.treebank import Block

ANY_SHAPE_WORD = "one"
PICK_VERBS = ["pick up", "take", "grab", "lift", "remove", "pick"]
MOVE_VERBS = ["move", "put", "place", "shift"]
DESTINATION_CONNECTORS = ["onto", "and put it on", "and place it on", "and drop it on"]
RELATIVE = ["", "", "that is ", "which is "]
CORNER_NAMES = {(7, 7): "near left", (0, 7): "near right", (7, 0): "far left", (0, 0): "far right"}
EDGE_NAMES = {("x", 7): "left", ("x", 0): "right", ("y", 7): "near", ("y", 0): "far"}
NUMBER_WORDS = {2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven", 8: "eight"}
SUPERLATIVES = {  # name -> (key over a block, adjective forms, postfix forms)
    "leftmost": (lambda b: b.x, ["leftmost"], ["furthest to the left"]),
    "rightmost": (lambda b: -b.x, ["rightmost"], ["furthest to the right"]),
    "highest": (lambda b: b.z, ["highest", "topmost"], []),
    "lowest": (lambda b: -b.z, ["lowest"], []),
    "nearest": (lambda b: b.y, [], ["closest to you", "nearest to the robot", "nearest to you"]),
    "farthest": (lambda b: -b.y, [], ["farthest from you", "furthest from the robot"]),
}


@dataclass(frozen=True)
class Qualifier:
    """A spatial predicate that holds for the target, with one way of saying it."""

    holds: Callable[[int], bool]  # block index -> bool
    text: str


class Scene3D:
    """Index of a layout's blocks by cell, with the relations the grammar talks about."""

    def __init__(self, blocks: Sequence[Block]):
        self.blocks = list(blocks)
        self.at = {b.cell: i for i, b in enumerate(self.blocks)}
        self.height: dict[tuple[int, int], int] = {}
        for b in self.blocks:
            self.height[(b.x, b.y)] = max(self.height.get((b.x, b.y), 0), b.z + 1)

    def below(self, i: int) -> int | None:
        b = self.blocks[i]
        return self.at.get((b.x, b.y, b.z - 1))

    def above(self, i: int) -> int | None:
        b = self.blocks[i]
        return self.at.get((b.x, b.y, b.z + 1))

    def matches(self, i: int, colour: str, shape: str | None) -> bool:
        b = self.blocks[i]
        return b.color == colour and (shape is None or b.shape == shape)


def _ref(rng: np.random.Generator, colour: str, shape: str | None) -> str:
    word = ANY_SHAPE_WORD if shape is None else str(rng.choice(SHAPE_WORDS[shape]))
    return f"the {rng.choice(COLOUR_WORDS[colour])} {word}"


def _say(rng: np.random.Generator, options: Sequence[str]) -> str:
    return str(options[int(rng.integers(len(options)))])


def qualifiers_for(scene: Scene3D, t: int, rng: np.random.Generator) -> list[Qualifier]:
    """Every qualifier the grammar knows that is true of block `t`, each with a random wording."""
    b = scene.blocks[t]
    out: list[Qualifier] = []
    ref_shapes = lambda blk: [blk.shape, None] if rng.random() < 0.25 else [blk.shape]

    below = scene.below(t)
    if below is not None:
        r = scene.blocks[below]
        for shape in ref_shapes(r):

            def on_top_of(i: int, c: str = r.color, s: str | None = shape) -> bool:
                return (j := scene.below(i)) is not None and scene.matches(j, c, s)

            out.append(
                Qualifier(
                    on_top_of,
                    f"{_say(rng, ['on top of', 'sitting on', 'resting on'])} {_ref(rng, r.color, shape)}",
                )
            )
        stack_colours = {scene.blocks[scene.at[(b.x, b.y, z)]].color for z in range(b.z)}
        if b.z >= 2 and len(stack_colours) >= 2 and scene.above(t) is None:
            cols = sorted(stack_colours)
            rng.shuffle(cols)
            words = [str(rng.choice(COLOUR_WORDS[c])) for c in cols]
            listed = ", ".join(words[:-1]) + " and " + words[-1]
            form = _say(rng, [f"the {listed} stack", f"the stack of {listed} blocks"])

            def on_stack(i: int, want=frozenset(stack_colours)) -> bool:
                c = scene.blocks[i]
                if c.z < 2 or scene.above(i) is not None:
                    return False
                return {scene.blocks[scene.at[(c.x, c.y, z)]].color for z in range(c.z)} == want

            out.append(Qualifier(on_stack, f"on top of {form}"))
    above = scene.above(t)
    if above is not None:
        r = scene.blocks[above]
        for shape in ref_shapes(r):

            def under(i: int, c: str = r.color, s: str | None = shape) -> bool:
                return (j := scene.above(i)) is not None and scene.matches(j, c, s)

            out.append(
                Qualifier(
                    under,
                    f"{_say(rng, ['under', 'below', 'beneath', 'supporting'])} {_ref(rng, r.color, shape)}",
                )
            )
    if b.z == 0:
        out.append(
            Qualifier(
                lambda i: scene.blocks[i].z == 0, _say(rng, ["on the table", "on the board", "sitting on the table"])
            )
        )
    if b.z > 0 and above is None:
        out.append(Qualifier(lambda i: scene.blocks[i].z > 0 and scene.above(i) is None, "at the top of a stack"))
    if b.z == 0 and above is not None:
        out.append(
            Qualifier(lambda i: scene.blocks[i].z == 0 and scene.above(i) is not None, "at the bottom of a stack")
        )
    h = scene.height[(b.x, b.y)]
    if h >= 2:

        def in_stack_of(i: int, h: int = h) -> bool:
            return scene.height[(scene.blocks[i].x, scene.blocks[i].y)] == h

        out.append(Qualifier(in_stack_of, f"in the stack of {NUMBER_WORDS[h]} blocks"))
    for j, r in enumerate(scene.blocks):
        if j == t:
            continue
        if r.z == b.z and abs(r.x - b.x) + abs(r.y - b.y) == 1:

            def beside(i: int, c=r.color, s=r.shape) -> bool:
                bi = scene.blocks[i]
                return any(
                    scene.matches(k, c, s)
                    for k in (
                        scene.at.get((bi.x + dx, bi.y + dy, bi.z)) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
                    )
                    if k is not None
                )

            out.append(Qualifier(beside, f"{_say(rng, ['next to', 'beside'])} {_ref(rng, r.color, r.shape)}"))
        if r.y == b.y and r.x != b.x:
            side = "left" if b.x > r.x else "right"
            sign = 1 if side == "left" else -1

            def lateral(i: int, c=r.color, s=r.shape, sign=sign) -> bool:
                bi = scene.blocks[i]
                return any(
                    scene.matches(k, c, s) and scene.blocks[k].y == bi.y and sign * (bi.x - scene.blocks[k].x) > 0
                    for k in range(len(scene.blocks))
                )

            out.append(Qualifier(lateral, f"to the {side} of {_ref(rng, r.color, r.shape)}"))
    if (b.x, b.y) in CORNER_NAMES:
        name = CORNER_NAMES[(b.x, b.y)]

        def in_corner(i: int, cell: tuple[int, int] = (b.x, b.y)) -> bool:
            return (scene.blocks[i].x, scene.blocks[i].y) == cell

        out.append(Qualifier(in_corner, f"in the {name} corner"))
    for (axis, value), name in EDGE_NAMES.items():
        if getattr(b, axis) == value:

            def at_edge(i: int, a: str = axis, v: int = value) -> bool:
                return getattr(scene.blocks[i], a) == v

            out.append(Qualifier(at_edge, f"at the {name} edge"))
    return out


def _unique_superlative(scene: Scene3D, pool: list[int], t: int) -> list[str]:
    """Superlatives under which `t` is the single extreme block of `pool`."""
    names = []
    for name, (key, _, _) in SUPERLATIVES.items():
        values = [key(scene.blocks[i]) for i in pool]
        best = max(values)
        if key(scene.blocks[t]) == best and values.count(best) == 1:
            names.append(name)
    return names


def describe(blocks: Sequence[Block], t: int, rng: np.random.Generator) -> str | None:
    """A referring expression that fits block `t` and no other block, or None if the grammar
    cannot single it out (which depends on the layout alone, not on `rng`)."""
    if rng.random() < 0.12:  # "the red one": colour alone, when that still works
        text = _describe(blocks, t, rng, name_shape=False)
        if text is not None:
            return text
    return _describe(blocks, t, rng, name_shape=True)


def _describe(blocks: Sequence[Block], t: int, rng: np.random.Generator, name_shape: bool) -> str | None:
    scene = Scene3D(blocks)
    target = scene.blocks[t]
    shape = target.shape if name_shape else None
    pool = [i for i in range(len(blocks)) if scene.matches(i, target.color, shape)]
    quals = qualifiers_for(scene, t, rng)
    rng.shuffle(quals)

    chosen: list[Qualifier] = []
    superlative: str | None = None
    if len(pool) == 1:
        if quals and rng.random() < 0.35:  # crowd workers often say more than needed
            chosen = [quals[0]]
    else:
        found = False
        for q in quals:
            if [i for i in pool if q.holds(i)] == [t]:
                chosen, found = [q], True
                break
        if not found or rng.random() < 0.3:
            sups = _unique_superlative(scene, pool, t)
            if sups and (not found or rng.random() < 0.5):
                chosen, superlative, found = [], str(rng.choice(sups)), True
        if not found:
            for q1, q2 in combinations(quals, 2):
                if [i for i in pool if q1.holds(i) and q2.holds(i)] == [t]:
                    chosen, found = [q1, q2], True
                    break
        if not found:
            for q in quals:
                sub = [i for i in pool if q.holds(i)]
                sups = _unique_superlative(scene, sub, t)
                if sups:
                    chosen, superlative, found = [q], str(rng.choice(sups)), True
                    break
        if not found:
            return None

    colour = str(rng.choice(COLOUR_WORDS[target.color]))
    noun = ANY_SHAPE_WORD if shape is None else str(rng.choice(SHAPE_WORDS[target.shape]))
    adjective, postfix = "", ""
    if superlative:
        _, adjectives, postfixes = SUPERLATIVES[superlative]
        forms = [("adj", a) for a in adjectives] + [("post", p) for p in postfixes]
        kind, word = forms[int(rng.integers(len(forms)))]
        adjective, postfix = (f"{word} ", "") if kind == "adj" else ("", f" {word}")
    text = f"the {adjective}{colour} {noun}{postfix}"
    for n, q in enumerate(chosen):
        text += " " + (_say(rng, RELATIVE) if n == 0 else _say(rng, ["that is ", "which is "])) + q.text
    return text


def destination(blocks: Sequence[Block], after: Sequence[Block], moved: int, rng: np.random.Generator) -> str:
    """Where the moved block ends up, said loosely (the resolver ignores it)."""
    dest = after[moved]
    support = next((b for b in after if b.cell == (dest.x, dest.y, dest.z - 1)), None)
    if support is not None:
        return _ref(rng, support.color, support.shape)
    if (dest.x, dest.y) in CORNER_NAMES:
        return f"the table in the {CORNER_NAMES[(dest.x, dest.y)]} corner"
    return _say(rng, ["the table", "the board", "an empty square"])


def command(blocks: Sequence[Block], after: Sequence[Block], t: int, rng: np.random.Generator) -> str | None:
    """One command to pick up (or move) block `t`; None if it cannot be singled out."""
    np_text = describe(blocks, t, rng)
    if np_text is None:
        return None
    please = "please " if rng.random() < 0.1 else ""
    if rng.random() < 0.55:
        text = f"{please}{_say(rng, PICK_VERBS)} {np_text}"
    elif rng.random() < 0.5:
        text = f"{please}{_say(rng, MOVE_VERBS)} {np_text} onto {destination(blocks, after, t, rng)}"
    else:
        text = (
            f"{please}{_say(rng, ['pick up', 'take', 'grab', 'lift'])} {np_text} "
            f"{_say(rng, DESTINATION_CONNECTORS[1:])} {destination(blocks, after, t, rng)}"
        )
    if rng.random() < 0.2:
        text += "."
    return text[0].upper() + text[1:] if rng.random() < 0.3 else text


def corrupt(text: str, true_colour: str, rng: np.random.Generator) -> tuple[str, str]:
    """A faulty version of a command, as annotators flagged them, and the annotation."""
    words = text.split(" ")
    colour_at = [
        i for i, w in enumerate(words) if w.lower().strip(".") in {v for vs in COLOUR_WORDS.values() for v in vs}
    ]
    if colour_at and rng.random() < 0.6:
        i = colour_at[0]
        wrong = [c for c in COLOUR_WORDS if c != true_colour]
        words[i] = str(rng.choice(wrong))
        return " ".join(words), "Wrong colour: does not match the scene"
    i = int(rng.integers(len(words)))
    w = words[i]
    if len(w) > 3:
        j = int(rng.integers(1, len(w) - 1))
        words[i] = w[:j] + w[j + 1 :] if rng.random() < 0.5 else w[:j] + w[j] + w[j:]
        return " ".join(words), "Spelling mistake"
    return " ".join(words[: max(2, len(words) // 2)]), "Incomplete command"
