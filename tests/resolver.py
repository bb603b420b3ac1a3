"""An independent interpreter of the generator's commands: parses the text alone and returns the
blocks of a layout that fit it. It shares no code with pipeline/etr_language.py beyond the written
semantics in that module's docstring, so a generated command that does not single out its target
(or does not parse) shows up as a test failure.
"""
from __future__ import annotations

import re
from typing import Callable, Sequence

COLOURS = {
    "blue": "blue", "cyan": "cyan", "turquoise": "cyan", "light blue": "cyan", "red": "red",
    "yellow": "yellow", "green": "green", "magenta": "magenta", "purple": "magenta",
    "pink": "magenta", "white": "white", "gray": "gray", "grey": "gray",
}
SHAPES = {"cube": "cube", "block": "cube", "box": "cube", "brick": "cube", "pyramid": "prism",
          "prism": "prism", "triangle": "prism", "one": None}
VERBS = ["pick up", "take", "grab", "lift", "remove", "move", "put", "place", "shift", "pick"]
CUTS = [" onto ", " and put it on ", " and place it on ", " and drop it on "]
NUMBERS = {"two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "seven": 7, "eight": 8}

_C = "|".join(sorted(COLOURS, key=len, reverse=True))
_S = "|".join(SHAPES)
REF = rf"the ({_C}) ({_S})"
Pred = Callable[[int], bool]


class Unparsed(ValueError):
    pass


class _World:
    def __init__(self, blocks: Sequence[tuple[str, str, int, int, int]]):
        self.b = list(blocks)  # (shape, colour, x, y, z)
        self.cell = {(x, y, z): i for i, (_, _, x, y, z) in enumerate(self.b)}

    def fits(self, i: int, colour: str, shape: str | None) -> bool:
        return self.b[i][1] == colour and (shape is None or self.b[i][0] == shape)

    def neighbour(self, i: int, dz: int) -> int | None:
        _, _, x, y, z = self.b[i]
        return self.cell.get((x, y, z + dz))

    def height(self, i: int) -> int:
        _, _, x, y, _ = self.b[i]
        return 1 + max(z for (cx, cy, z) in self.cell if (cx, cy) == (x, y))


def _ref(m: re.Match, k: int = 1) -> tuple[str, str | None]:
    return COLOURS[m.group(k)], SHAPES[m.group(k + 1)]


def _qualifier(w: _World, text: str) -> Pred:
    """The predicate of one qualifier phrase."""
    if m := re.fullmatch(rf"(?:on top of|sitting on|resting on) {REF}", text):
        c, s = _ref(m)
        return lambda i: (j := w.neighbour(i, -1)) is not None and w.fits(j, c, s)
    if m := re.fullmatch(rf"(?:under|below|beneath|supporting) {REF}", text):
        c, s = _ref(m)
        return lambda i: (j := w.neighbour(i, +1)) is not None and w.fits(j, c, s)
    if m := re.fullmatch(r"on top of the (?:stack of )?(.+?)(?: stack| blocks)", text):
        names = re.split(r", | and ", m.group(1))
        if not all(n in COLOURS for n in names):
            raise Unparsed(text)
        want = {COLOURS[n] for n in names}

        def on_stack(i: int) -> bool:
            _, _, x, y, z = w.b[i]
            return (z >= 2 and w.neighbour(i, +1) is None
                    and {w.b[w.cell[(x, y, k)]][1] for k in range(z)} == want)
        return on_stack
    if text in ("on the table", "on the board", "sitting on the table"):
        return lambda i: w.b[i][4] == 0
    if text == "at the top of a stack":
        return lambda i: w.b[i][4] > 0 and w.neighbour(i, +1) is None
    if text == "at the bottom of a stack":
        return lambda i: w.b[i][4] == 0 and w.neighbour(i, +1) is not None
    if m := re.fullmatch(r"in the stack of (\w+) blocks", text):
        n = NUMBERS[m.group(1)]
        return lambda i: w.height(i) == n
    if m := re.fullmatch(rf"(?:next to|beside) {REF}", text):
        c, s = _ref(m)

        def beside(i: int) -> bool:
            _, _, x, y, z = w.b[i]
            return any((j := w.cell.get((x + dx, y + dy, z))) is not None and w.fits(j, c, s)
                       for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)))
        return beside
    if m := re.fullmatch(rf"to the (left|right) of {REF}", text):
        sign = 1 if m.group(1) == "left" else -1
        c, s = _ref(m, 2)
        return lambda i: any(w.fits(j, c, s) and w.b[j][3] == w.b[i][3]
                             and sign * (w.b[i][2] - w.b[j][2]) > 0 for j in range(len(w.b)))
    if m := re.fullmatch(r"in the (near|far) (left|right) corner", text):
        cell = (7 if m.group(2) == "left" else 0, 7 if m.group(1) == "near" else 0)
        return lambda i: (w.b[i][2], w.b[i][3]) == cell
    if m := re.fullmatch(r"at the (left|right|near|far) edge", text):
        axis, value = {"left": (2, 7), "right": (2, 0), "near": (3, 7), "far": (3, 0)}[m.group(1)]
        return lambda i: w.b[i][axis] == value
    raise Unparsed(text)


SUPER_ADJ = {"leftmost": (2, 1), "rightmost": (2, -1), "highest": (4, 1), "topmost": (4, 1),
             "lowest": (4, -1)}
SUPER_POST = {"closest to you": (3, 1), "nearest to the robot": (3, 1), "nearest to you": (3, 1),
              "farthest from you": (3, -1), "furthest from the robot": (3, -1),
              "furthest to the left": (2, 1), "furthest to the right": (2, -1)}


def resolve(text: str, blocks: Sequence[tuple[str, str, int, int, int]]) -> list[int]:
    """Indices of the blocks that fit the command `text`; raises Unparsed if it does not parse."""
    w = _World(blocks)
    t = text.strip().rstrip(".").lower()
    t = t.removeprefix("please ")
    verb = next((v for v in VERBS if t.startswith(v + " ")), None)
    if verb is None:
        raise Unparsed(f"no verb: {text!r}")
    t = t[len(verb) + 1:]
    cut = min((t.find(c) for c in CUTS if c in t), default=-1)
    if cut >= 0:
        t = t[:cut]
    adj = "|".join(SUPER_ADJ)
    m = re.fullmatch(rf"the (?:({adj}) )?({_C}) ({_S})(.*)", t)
    if not m:
        raise Unparsed(f"no head noun phrase: {text!r}")
    colour, shape = COLOURS[m.group(2)], SHAPES[m.group(3)]
    rest = m.group(4)
    superlative = SUPER_ADJ.get(m.group(1)) if m.group(1) else None
    for post, sup in SUPER_POST.items():
        if rest == " " + post or rest.startswith(" " + post + " "):
            if superlative:
                raise Unparsed(f"two superlatives: {text!r}")
            superlative, rest = sup, rest[len(post) + 1:]
    chunks = [c.strip() for c in re.split(r" (?:that is|which is) ", " " + rest + " ")]
    preds = [_qualifier(w, c) for c in chunks if c]
    pool = [i for i in range(len(w.b)) if w.fits(i, colour, shape) and all(p(i) for p in preds)]
    if superlative and pool:
        axis, sign = superlative
        best = max(sign * w.b[i][axis] for i in pool)
        pool = [i for i in pool if sign * w.b[i][axis] == best]
    return pool
