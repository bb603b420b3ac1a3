"""Block geometry: corner points, centroid, pose on the board and distance to the surface of a
cube or square pyramid."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from core.board import Board
from core.noise import BlockNoise
from datagen.render.specs import BlockSpec

# Block pose: local frame centred at the block's box centre (`Board.cell_centre`), axes along the
# board's. Noise (core.noise.block_noise) scales and rotates about the block's centroid (the box
# centre for cubes, a quarter height above the base for pyramids), rotation R = Rz @ Ry @ Rx
# (extrinsic x, then y, then z), then displaces it along the board axes.


def local_vertices(shape: str, size: float) -> np.ndarray:
    """Corner points of a block in its local frame (origin at the box centre)."""
    h = size / 2
    if shape == "cube":
        return np.array([[sx, sy, sz] for sx in (-h, h) for sy in (-h, h) for sz in (-h, h)])
    return np.array([[-h, -h, -h], [h, -h, -h], [h, h, -h], [-h, h, -h], [0.0, 0.0, h]])


def centroid_offset(shape: str, size: float) -> np.ndarray:
    """Centroid in the local frame: the box centre for cubes, a quarter height above the base
    for square pyramids (base at -size/2, apex at +size/2)."""
    return np.array([0.0, 0.0, 0.0 if shape == "cube" else -size / 4])


def euler_xyz(rot: np.ndarray) -> np.ndarray:
    """R = Rz @ Ry @ Rx for rotation angles (rad) about x, y, z."""
    (cx, cy, cz), (sx, sy, sz) = np.cos(rot), np.sin(rot)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def block_transforms(board: Board, blocks: Sequence[BlockSpec], noise: BlockNoise) -> np.ndarray:
    """(n, 4, 4) local -> board transforms of the blocks (scale included), in block order."""
    out = np.zeros((len(blocks), 4, 4))
    for i, b in enumerate(blocks):
        c = board.cell_centre(b.x, b.y, b.z)
        g = centroid_offset(b.shape, board.block_size)
        RS = euler_xyz(noise.rotation[i]) @ np.diag(noise.scale[i])
        out[i, :3, :3] = RS
        out[i, :3, 3] = c + noise.displacement[i] + g - RS @ g
        out[i, 3, 3] = 1.0
    return out


def signed_distance(shape: str, size: float, q: np.ndarray) -> np.ndarray:
    """Approximate signed distance (local units, < 0 inside) of local points q (..., 3) to a
    block's surface: the largest of its face-plane distances (exact near the faces)."""
    h = size / 2
    if shape == "cube":
        return np.max(np.abs(q) - h, axis=-1)
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    s5 = np.sqrt(5.0)  # side planes 2|x| + z = h (through the apex and a base edge)
    side = (2 * np.maximum(np.abs(x), np.abs(y)) + z - h) / s5
    return np.maximum(side, -z - h)
