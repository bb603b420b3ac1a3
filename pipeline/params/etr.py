"""Schema of params.yaml `etr`: the treebank source and the built-in generator."""

from __future__ import annotations

from core.blocks import COLOURS, SHAPES
from core.params import Bool, Float, Int, Section, Seq, Spec, Table, Text


def _class_name(name: str) -> str | None:
    """A class of the ETR treebank: <shape>_<colour>, e.g. prism_red."""
    shape, _, colour = name.partition("_")
    if shape in SHAPES and colour in COLOURS:
        return None
    return (
        f"unknown block class; expected <shape>_<colour> with a shape of {', '.join(SHAPES)} "
        f"and a colour of {', '.join(COLOURS)}"
    )


GENERATOR = Section(
    {
        "layouts": Int(lo=2),
        "chain_length": Int(lo=2),
        "blocks_per_layout": Section({"min": Int(lo=1), "max": Int(lo=1), "mean": Float(lo=0, lo_open=True)}),
        "max_height": Int(lo=1, hi=8),
        "stack_probability": Float(lo=0, hi=1),
        "stack_height_decay": Float(lo=0, hi=1, lo_open=True),
        "commands_per_scene": Seq(Int(lo=1), length=2, ordered=True),
        "commented_fraction": Float(lo=0, hi=1),
        "fully_commented_scenes": Int(lo=0),
        "dead_end_scenes": Int(lo=0),
        "unused_layouts": Int(lo=0),
        "density": Section({"centre": Float(lo=0), "corners": Float(lo=0), "width": Float(lo=0, lo_open=True)}),
        "class_weights": Table(Float(lo=0), name=_class_name),
    }
)

SECTION: dict[str, Spec] = {
    "etr": Section(
        {
            "source": Text(),  # synthetic, or a treebank folder or .zip
            "discard_commented": Bool(),
            "max_words": Int(lo=0),  # 0 = any length
            "generator": GENERATOR,
        }
    )
}
