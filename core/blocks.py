"""Block vocabulary shared by every stage: ETR shapes and colours, the 16 class names and their
fixed index order, and the display colours the renderer uses."""

from __future__ import annotations

# ETR's names. The paper calls ETR's prisms pyramids; class names use the paper's word.
SHAPES = ("cube", "prism")
COLOURS = ("blue", "cyan", "red", "yellow", "green", "magenta", "white", "gray")
CLASS_SHAPE = {"cube": "cube", "prism": "pyramid"}

# The fixed class index order (written into shard metadata): cubes first, then pyramids.
CLASS_NAMES = tuple(f"{CLASS_SHAPE[s]}_{c}" for s in SHAPES for c in COLOURS)
CLASS_INDEX = {name: i for i, name in enumerate(CLASS_NAMES)}

# The words that name each colour and shape in ETR's commands (the generator draws from them;
# prediction reads the colour and shape a sentence names with them).
COLOUR_WORDS = {
    "blue": ["blue"],
    "cyan": ["cyan", "turquoise", "light blue"],
    "red": ["red"],
    "yellow": ["yellow"],
    "green": ["green"],
    "magenta": ["magenta", "purple", "pink"],
    "white": ["white"],
    "gray": ["gray", "grey"],
}
SHAPE_WORDS = {"cube": ["cube", "block", "box", "brick"], "prism": ["pyramid", "prism", "triangle"]}

# Linear RGB in [0, 1] for rendering; chosen to read as the ETR colour names under room light.
COLOUR_RGB = {
    "blue": (0.08, 0.22, 0.85),
    "cyan": (0.10, 0.78, 0.85),
    "red": (0.85, 0.08, 0.07),
    "yellow": (0.95, 0.85, 0.10),
    "green": (0.10, 0.65, 0.15),
    "magenta": (0.85, 0.12, 0.75),
    "white": (0.92, 0.92, 0.90),
    "gray": (0.45, 0.45, 0.47),
}


def class_name(shape: str, colour: str) -> str:
    """`cube_red`, `pyramid_white`, ... from an ETR shape (`cube`/`prism`) and colour."""
    if shape not in CLASS_SHAPE:
        raise ValueError(f"unknown shape {shape!r}; expected one of {SHAPES}")
    if colour not in COLOURS:
        raise ValueError(f"unknown colour {colour!r}; expected one of {COLOURS}")
    return f"{CLASS_SHAPE[shape]}_{colour}"
