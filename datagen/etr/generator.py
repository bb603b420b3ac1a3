"""The built-in ETR-format generator: ETR-like layouts, scenes and commands, written as a treebank
folder that the regular reader then parses (so the reader runs on every `dvc repro`).

Layouts come in chains: each layout differs from the next by one moved block, and every link gives
two scenes (the move and its reverse), so 125 chains of 5 layouts make the paper's 625 layouts and
1000 scenes. Blocks favour the centre and the corners of the board and stack with decreasing
probability; the class mix follows the paper's class table; prisms only ever sit on top.

Beside the chains, the treebank takes the structures a real one may have and the reader must
handle: `dead_end_scenes` scenes from a chain layout to a new layout that starts no scene (an
after-layout only; its before-layout shares it with the chain's scenes), and `unused_layouts`
layouts that appear in no scene (the reader discards them). Neither adds a sample layout, so
`layouts` stays the number of layouts that start a scene.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from core.files import write_bytes
from core.params import ParamsError
from core.rng import rng_for
from datagen.etr.language import command, corrupt
from datagen.etr.treebank import BOARD_CELLS, Block, Command, Layout, Scene, moved_block
from datagen.etr.writer import treebank_xml

COMMENTS = ("Ambiguous reference", "Does not match the scene")


@dataclass(frozen=True)
class GeneratorParams:
    layouts: int
    chain_length: int
    blocks_min: int
    blocks_max: int
    blocks_mean: float
    max_height: int
    stack_probability: float
    stack_height_decay: float
    commands_min: int
    commands_max: int
    commented_fraction: float
    fully_commented_scenes: int
    density_centre: float
    density_corners: float
    density_width: float
    class_weights: tuple[tuple[str, str, float], ...]  # (shape, colour, weight)
    dead_end_scenes: int  # scenes whose after-layout starts no scene
    unused_layouts: int  # layouts in no scene

    @classmethod
    def from_params(cls, g: Mapping[str, Any]) -> GeneratorParams:
        bpl, dens = g["blocks_per_layout"], g["density"]
        """From `etr.generator` (checked by pipeline.params.etr; every key required)."""
        weights = []
        for name, w in g["class_weights"].items():
            shape, colour = name.split("_", 1)
            weights.append((shape, colour, float(w)))
        return cls(
            layouts=int(g["layouts"]),
            chain_length=int(g["chain_length"]),
            blocks_min=int(bpl["min"]),
            blocks_max=int(bpl["max"]),
            blocks_mean=float(bpl["mean"]),
            max_height=int(g["max_height"]),
            stack_probability=float(g["stack_probability"]),
            stack_height_decay=float(g["stack_height_decay"]),
            commands_min=int(g["commands_per_scene"][0]),
            commands_max=int(g["commands_per_scene"][1]),
            commented_fraction=float(g["commented_fraction"]),
            fully_commented_scenes=int(g["fully_commented_scenes"]),
            density_centre=float(dens["centre"]),
            density_corners=float(dens["corners"]),
            density_width=float(dens["width"]),
            class_weights=tuple(weights),
            dead_end_scenes=int(g["dead_end_scenes"]),
            unused_layouts=int(g["unused_layouts"]),
        )


def cell_weights(p: GeneratorParams) -> np.ndarray:
    """8 x 8 weights (indexed [x, y]) with bumps at the centre and at the four corners."""
    g = np.arange(BOARD_CELLS, dtype=float)
    x, y = np.meshgrid(g, g, indexing="ij")
    bump = lambda cx, cy: np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * p.density_width**2))
    c = (BOARD_CELLS - 1) / 2
    corners = sum(bump(cx, cy) for cx in (0, BOARD_CELLS - 1) for cy in (0, BOARD_CELLS - 1))
    return 1.0 + p.density_centre * bump(c, c) + p.density_corners * corners


class _Builder:
    """Places and moves blocks under the physical rules: on the board or on a cube, one per cell."""

    def __init__(self, p: GeneratorParams, rng: np.random.Generator):
        self.p, self.rng = p, rng
        w = cell_weights(p).ravel()
        self.cell_p = w / w.sum()
        self.counts = np.zeros(len(self.cell_p))  # blocks per cell over the layouts made so far
        cw = np.array([c[2] for c in p.class_weights])
        self.classes = [(c[0], c[1]) for c in p.class_weights]
        self.class_p = cw / cw.sum()

    def _pick_cell(self, stacks: dict[tuple[int, int], list[Block]], exclude=()) -> tuple[int, int] | None:
        """A cell to put a block on: an existing stack (rarer the higher it is; never on a prism)
        with probability `stack_probability`, else a free cell by density weight."""
        tops = [
            c
            for c, s in stacks.items()
            if s and c not in exclude and s[-1].shape == "cube" and len(s) < self.p.max_height
        ]
        if tops and self.rng.random() < self.p.stack_probability:
            w = np.array([self.p.stack_height_decay ** len(stacks[c]) for c in tops])
            return tops[int(self.rng.choice(len(tops), p=w / w.sum()))]
        free = np.array(
            [
                (k // BOARD_CELLS, k % BOARD_CELLS) not in exclude
                and not stacks.get((k // BOARD_CELLS, k % BOARD_CELLS))
                for k in range(len(self.cell_p))
            ]
        )
        if not free.any():
            return None
        # steer towards the target density: a cell that already has more than its share is
        # chosen less often (chains copy their blocks into several layouts, so plain sampling
        # would leave the realised density far noisier than the weights)
        expected = self.cell_p * self.counts.sum() + 5.0
        w = self.cell_p * free * np.exp(-3.0 * (self.counts - expected + 5.0) / expected)
        k = int(self.rng.choice(len(w), p=w / w.sum()))
        return (k // BOARD_CELLS, k % BOARD_CELLS)

    def record(self, blocks: list[Block]) -> None:
        """Count a finished layout's blocks towards the realised density."""
        for b in blocks:
            self.counts[b.x * BOARD_CELLS + b.y] += 1

    def layout(self) -> list[Block]:
        p = self.p
        n = int(
            np.clip(p.blocks_min + self.rng.poisson(max(p.blocks_mean - p.blocks_min, 0.0)), p.blocks_min, p.blocks_max)
        )
        stacks: dict[tuple[int, int], list[Block]] = {}
        blocks: list[Block] = []
        for _ in range(n):
            cell = self._pick_cell(stacks)
            if cell is None:
                break
            shape, colour = self.classes[int(self.rng.choice(len(self.classes), p=self.class_p))]
            b = Block(shape, colour, cell[0], cell[1], len(stacks.get(cell, [])))
            stacks.setdefault(cell, []).append(b)
            blocks.append(b)
        return blocks

    def move(self, blocks: list[Block]) -> tuple[list[Block], int] | None:
        """The layout after moving one top block elsewhere, and that block's index."""
        occupied = {b.cell for b in blocks}
        tops = [i for i, b in enumerate(blocks) if (b.x, b.y, b.z + 1) not in occupied]
        i = int(self.rng.choice(tops))
        b = blocks[i]
        stacks: dict[tuple[int, int], list[Block]] = {}
        for j, o in sorted(enumerate(blocks), key=lambda jo: jo[1].z):
            if j != i:
                stacks.setdefault((o.x, o.y), []).append(o)
        cell = self._pick_cell(stacks, exclude={(b.x, b.y)})
        if cell is None:
            return None
        after = list(blocks)
        after[i] = Block(b.shape, b.color, cell[0], cell[1], len(stacks.get(cell, [])))
        return after, i


def generate(p: GeneratorParams, seed: int) -> tuple[list[Layout], list[Scene], list[Command], dict[int, str]]:
    """Layouts, scenes, commands and comment annotations of a whole synthetic treebank."""
    rng = rng_for(seed, "etr-generator")
    builder = _Builder(p, rng)
    layouts: list[Layout] = []
    scenes: list[Scene] = []
    commands: list[Command] = []
    seen: set[tuple] = set()
    if p.layouts < 2 or p.chain_length < 2:
        raise ValueError("params.yaml: etr.generator needs layouts >= 2 and chain_length >= 2")
    # every chain has at least chain_length layouts (a lone layout would start no scene);
    # the remainder lengthens the first chains by one (or shortens a single chain)
    n_chains = max(1, p.layouts // p.chain_length)
    extra = p.layouts - n_chains * p.chain_length
    for chain in range(n_chains):
        length = p.chain_length + extra // n_chains + (chain < extra % n_chains)
        chain_blocks: list[list[Block]] = []
        moves: list[int] = []
        while not chain_blocks:
            first = builder.layout()
            if len(first) >= 1 and tuple(first) not in seen:
                chain_blocks = [first]
        while len(chain_blocks) < length:
            step = builder.move(chain_blocks[-1])
            if step is None or tuple(step[0]) in seen or step[0] in chain_blocks:
                continue
            # the moved block must be describable before the move and (for the reverse scene) after
            probe = rng_for(seed, "probe", chain, len(chain_blocks))
            if command(chain_blocks[-1], step[0], step[1], probe) is None:
                continue
            if command(step[0], chain_blocks[-1], step[1], probe) is None:
                continue
            chain_blocks.append(step[0])
            moves.append(step[1])
        ids = []
        for blocks in chain_blocks:
            builder.record(blocks)
            seen.add(tuple(blocks))
            ids.append(len(layouts) + 1)
            layouts.append(Layout(ids[-1], tuple(blocks)))
        for k, moved in enumerate(moves):
            for before, after in ((k, k + 1), (k + 1, k)):
                sid = len(scenes) + 1
                scenes.append(Scene(sid, ids[before], ids[after]))
                n_cmd = int(rng.integers(p.commands_min, p.commands_max + 1))
                for _ in range(n_cmd):
                    text = command(chain_blocks[before], chain_blocks[after], moved, rng)
                    if text is None:  # describability depends on the layout alone: probed above
                        raise RuntimeError(f"scene {sid}: target cannot be described")
                    commands.append(Command(len(commands) + 1, sid, text))

    _add_dead_ends(p, builder, seed, layouts, scenes, commands, seen)
    for _ in range(p.unused_layouts):
        blocks = builder.layout()
        while not blocks or tuple(blocks) in seen:
            blocks = builder.layout()
        seen.add(tuple(blocks))
        layouts.append(Layout(len(layouts) + 1, tuple(blocks)))
    comments = _annotate(p, layouts, scenes, commands, rng)
    return layouts, scenes, commands, comments


def _add_dead_ends(
    p: GeneratorParams,
    builder: _Builder,
    seed: int,
    layouts: list[Layout],
    scenes: list[Scene],
    commands: list[Command],
    seen: set[tuple],
) -> None:
    """`p.dead_end_scenes` scenes, each from a distinct chain layout to a new layout (one block
    moved) that starts no scene, with their commands; appended to the lists."""
    rng, starts = builder.rng, [lay for lay in layouts]
    order = rng.permutation(len(starts))
    made = 0
    for k in order:
        if made == p.dead_end_scenes:
            break
        before = list(starts[int(k)].blocks)
        for attempt in range(20):
            step = builder.move(before)
            if step is None or tuple(step[0]) in seen:
                continue
            if command(before, step[0], step[1], rng_for(seed, "probe-dead-end", int(k), attempt)) is None:
                continue
            seen.add(tuple(step[0]))
            after = Layout(len(layouts) + 1, tuple(step[0]))
            layouts.append(after)
            sid = len(scenes) + 1
            scenes.append(Scene(sid, starts[int(k)].id, after.id))
            for _ in range(int(rng.integers(p.commands_min, p.commands_max + 1))):
                text = command(before, step[0], step[1], rng)
                if text is None:
                    raise RuntimeError(f"scene {sid}: target cannot be described")
                commands.append(Command(len(commands) + 1, sid, text))
            made += 1
            break
    if made < p.dead_end_scenes:
        raise ParamsError(
            "etr.generator.dead_end_scenes",
            f"made only {made} of {p.dead_end_scenes}: at "
            f"most one per layout that starts a scene ({len(starts)}), each with a describable move",
        )


def _annotate(
    p: GeneratorParams, layouts: list[Layout], scenes: list[Scene], commands: list[Command], rng: np.random.Generator
) -> dict[int, str]:
    """Corrupt a fraction of commands (as crowd workers erred) and annotate them as faulty; also
    annotate every command of a few scenes whose initial layout starts another scene too."""
    by_id = {lay.id: lay for lay in layouts}
    scene_of = {s.id: s for s in scenes}
    comments: dict[int, str] = {}
    n_bad = int(round(p.commented_fraction * len(commands)))
    for k in rng.choice(len(commands), size=n_bad, replace=False):
        c = commands[int(k)]
        s = scene_of[c.scene_id]
        before = by_id[s.before]
        moved, _ = moved_block(before, by_id[s.after])
        assert moved is not None  # every generated scene moves one top block to another column (_Builder.move)
        colour = before.blocks[moved].color
        text, note = corrupt(c.text, colour, rng)
        commands[int(k)] = Command(c.id, c.scene_id, text)
        comments[c.id] = note
    starts: dict[int, list[int]] = {}
    for s in scenes:
        starts.setdefault(s.before, []).append(s.id)
    shared = [sids[0] for sids in starts.values() if len(sids) >= 2]
    chosen = set(int(v) for v in rng.choice(shared, size=min(p.fully_commented_scenes, len(shared)), replace=False))
    for c in commands:
        if c.scene_id in chosen and c.id not in comments:
            comments[c.id] = COMMENTS[int(rng.integers(len(COMMENTS)))]
    return comments


def write_treebank(folder: str | Path, layouts, scenes, commands, comments) -> None:
    """Write the generated treebank as ETR XML files into `folder` (atomically, file by file)."""
    for name, data in treebank_xml(layouts, scenes, commands, comments).items():
        write_bytes(Path(folder) / name, data)
