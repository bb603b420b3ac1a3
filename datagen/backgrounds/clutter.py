"""Everyday room clutter: furniture along the walls and objects at the table's far end, clear
of the sheet."""

from __future__ import annotations

import numpy as np
import trimesh

from core.board import Board
from datagen.backgrounds.gl import pyrender
from datagen.backgrounds.meshes import BoxBatch, trimesh_node
from datagen.backgrounds.textures import _hsv


def _add_furniture(
    rng: np.random.Generator,
    scene: pyrender.Scene,
    boxes: BoxBatch,
    room: tuple[float, ...],
    floor_z: float,
    table: tuple[float, ...],
    zt: float,
) -> None:
    """Shelves with books, cabinets, a desk with a monitor, chairs, plants, boxes: room clutter
    along the walls, clear of the table."""
    rx0, rx1, ry0, ry1 = room
    tx0, tx1, ty0, ty1 = table
    slots: list[tuple[float, float]] = []
    for _ in range(int(rng.integers(6, 11))):
        side = int(rng.integers(3))
        if side == 0:  # along the front wall
            x, y, yaw = rx1 - 0.3, rng.uniform(ry0 + 0.5, ry1 - 0.5), np.pi / 2
        elif side == 1:
            x, y, yaw = rng.uniform(tx1 + 0.3, rx1 - 0.5), ry0 + 0.3, 0.0
        else:
            x, y, yaw = rng.uniform(tx1 + 0.3, rx1 - 0.5), ry1 - 0.3, 0.0
        if any(np.hypot(x - a, y - b) < 0.7 for a, b in slots):
            continue
        slots.append((x, y))
        kind = int(rng.integers(5))
        wood = _hsv(rng.uniform(20, 40), rng.uniform(0.2, 0.6), rng.uniform(0.3, 0.8))
        if kind == 0:  # shelf with books
            hgt, wid, dep = rng.uniform(1.2, 2.0), rng.uniform(0.6, 1.0), 0.3
            frame = wood if rng.random() < 0.5 else _hsv(0, 0, rng.uniform(0.6, 0.95))
            for sgn in (-1, 1):
                boxes.add(
                    [dep, 0.02, hgt] if yaw else [0.02, dep, hgt],
                    [x + (0 if yaw else sgn * wid / 2), y + (sgn * wid / 2 if yaw else 0), floor_z + hgt / 2],
                    frame,
                )
            n_shelf = int(hgt / 0.35)
            for k in range(n_shelf + 1):
                zk = floor_z + 0.05 + k * (hgt - 0.05) / n_shelf
                boxes.add([dep, wid, 0.02] if yaw else [wid, dep, 0.02], [x, y, zk], frame)
                if k < n_shelf:
                    pos = -wid / 2 + 0.03
                    while pos < wid / 2 - 0.06:
                        bw, bh = rng.uniform(0.02, 0.06), rng.uniform(0.18, 0.3)
                        c = _hsv(rng.uniform(0, 360), rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.9))
                        off = pos + bw / 2
                        boxes.add(
                            [0.2, bw, bh] if yaw else [bw, 0.2, bh],
                            [x + (0 if yaw else off), y + (off if yaw else 0), zk + 0.01 + bh / 2],
                            c,
                        )
                        pos += bw + 0.003
        elif kind == 1:  # cabinet
            e = [rng.uniform(0.4, 0.6), rng.uniform(0.6, 1.2), rng.uniform(0.7, 1.1)]
            boxes.add(
                e,
                [x, y, floor_z + e[2] / 2],
                _hsv(rng.uniform(0, 360), rng.uniform(0, 0.3), rng.uniform(0.4, 0.9)),
                yaw=yaw,
            )
        elif kind == 2:  # desk with monitor
            boxes.add([0.7, 1.2, 0.03], [x, y, floor_z + 0.72], wood, yaw=yaw)
            boxes.add([0.05, 0.05, 0.72], [x, y, floor_z + 0.36], wood * 0.6)
            boxes.add([0.03, 0.55, 0.33], [x, y, floor_z + 0.95], (0.05, 0.05, 0.06), yaw=yaw, roughness=0.3)
        elif kind == 3:  # plant
            pot = trimesh.creation.cylinder(radius=0.15, height=0.3)
            pot.apply_translation([x, y, floor_z + 0.15])
            scene.add(trimesh_node(pot, _hsv(rng.uniform(0, 40), 0.5, 0.6), smooth=True))
            for _ in range(8):
                leaf = trimesh.creation.icosphere(2, radius=rng.uniform(0.08, 0.16))
                leaf.apply_translation(
                    [x + rng.uniform(-0.15, 0.15), y + rng.uniform(-0.15, 0.15), floor_z + rng.uniform(0.4, 0.9)]
                )
                scene.add(trimesh_node(leaf, _hsv(rng.uniform(90, 140), 0.6, rng.uniform(0.25, 0.5)), smooth=True))
        else:  # stacked cardboard boxes
            zc = floor_z
            for _ in range(int(rng.integers(1, 4))):
                e = [rng.uniform(0.3, 0.5), rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.4)]
                boxes.add(
                    e,
                    [x, y, zc + e[2] / 2],
                    _hsv(rng.uniform(25, 35), 0.45, rng.uniform(0.5, 0.7)),
                    yaw=rng.uniform(-0.3, 0.3),
                )
                zc += e[2]
    # chairs near the table's far side
    for _ in range(int(rng.integers(0, 3))):
        cx, cy = tx1 + rng.uniform(0.15, 0.35), rng.uniform(ty0, ty1)
        c = _hsv(rng.uniform(0, 360), rng.uniform(0.2, 0.7), rng.uniform(0.2, 0.6))
        seat_z = floor_z + 0.45
        boxes.add([0.42, 0.42, 0.05], [cx, cy, seat_z], c)
        boxes.add([0.04, 0.42, 0.45], [cx + 0.2, cy, seat_z + 0.25], c)
        boxes.add([0.04, 0.04, 0.45], [cx, cy, floor_z + 0.22], (0.2, 0.2, 0.2), roughness=0.3)


def _far_from_sheet(board: Board, p_board: np.ndarray, clearance: float) -> bool:
    lo, hi = -board.margin - clearance, board.side + board.margin + clearance
    return not (lo < p_board[0] < hi and lo < p_board[1] < hi)


def _add_table_clutter(
    rng: np.random.Generator, scene: pyrender.Scene, boxes: BoxBatch, board: Board, table: tuple[float, ...], zt: float
) -> int:
    """A mug, a laptop, a pen or loose papers at the table's far end, well clear of the sheet
    (everyday room clutter, not the paper's distractor toys); returns how many."""
    tx0, tx1, ty0, ty1 = table
    T_wb = np.linalg.inv(board.board_to_torso())
    count = 0
    for _ in range(int(rng.integers(0, 4))):
        for _try in range(30):
            p = np.array([rng.uniform(tx0 + 0.1, tx1 - 0.1), rng.uniform(ty0 + 0.1, ty1 - 0.1), zt])
            pb = T_wb[:3, :3] @ p + T_wb[:3, 3]
            if _far_from_sheet(board, pb, 0.22) and pb[1] < board.side * 0.6:
                break
        else:
            continue
        count += 1
        kind = int(rng.integers(4))
        if kind == 0:
            mug = trimesh.creation.cylinder(radius=0.04, height=0.1)
            mug.apply_translation(p + [0, 0, 0.05])
            scene.add(
                trimesh_node(
                    mug, _hsv(rng.uniform(0, 360), rng.uniform(0, 0.7), rng.uniform(0.4, 0.95)), 0.3, smooth=True
                )
            )
        elif kind == 1:
            yaw = rng.uniform(-0.5, 0.5)
            boxes.add([0.24, 0.33, 0.02], p + [0, 0, 0.01], (0.55, 0.56, 0.58), yaw=yaw, roughness=0.35)
        elif kind == 2:
            pen = trimesh.creation.cylinder(radius=0.005, height=0.14)
            pen.apply_transform(
                trimesh.transformations.rotation_matrix(
                    np.pi / 2, [np.cos(rng.uniform(0, 3)), np.sin(rng.uniform(0, 3)), 0]
                )
            )
            pen.apply_translation(p + [0, 0, 0.005])
            scene.add(trimesh_node(pen, _hsv(rng.uniform(0, 360), 0.8, 0.6), 0.3, smooth=True))
        else:
            boxes.add(
                [0.21, 0.297, 0.0005], p + [0, 0, 0.0003], (0.9, 0.9, 0.88), yaw=rng.uniform(-0.6, 0.6), roughness=0.9
            )
    return count
