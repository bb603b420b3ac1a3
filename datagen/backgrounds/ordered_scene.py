"""A pyrender scene that draws the same way in every run."""

from __future__ import annotations

from collections.abc import MutableSet
from typing import Any

from datagen.backgrounds.gl import pyrender


class _InsertionOrderedSet(MutableSet):
    """A set that iterates in insertion order (a dict's keys); set operators keep that order."""

    def __init__(self, items=()):
        self._items = dict.fromkeys(items)

    def __contains__(self, item) -> bool:
        return item in self._items

    def __iter__(self):
        return iter(list(self._items))

    def __len__(self) -> int:
        return len(self._items)

    def add(self, item) -> None:
        self._items[item] = None

    def discard(self, item) -> None:
        self._items.pop(item, None)

    def remove(self, item) -> None:
        del self._items[item]

    def copy(self) -> _InsertionOrderedSet:
        return _InsertionOrderedSet(self._items)


class OrderedScene(pyrender.Scene):
    """A pyrender.Scene (0.1.45) whose node collections iterate in the order nodes were added.

    pyrender keeps a scene's nodes in plain sets of objects hashed by id(), so their iteration
    order follows memory addresses and changes from run to run. Two things in its renderer follow
    that order: the draw order of opaque meshes at the same distance from the camera (it sorts
    by the distance of each node's origin, and a mesh with its geometry in the vertices sits at
    the origin: most of a room), which decides which of two surfaces meeting at an edge or in a
    plane wins the depth test; and the order of the lights in the shader's sum (float
    rounding). Both changed a few pixels of a photo (up to ~50 levels) between identical runs.
    Here the draw order is pyrender's distance sort with ties in insertion order, and the lights
    are summed in insertion order (point, spot, then directional lights)."""

    _SETS = (
        "_nodes",
        "_mesh_nodes",
        "_point_light_nodes",
        "_spot_light_nodes",
        "_directional_light_nodes",
        "_camera_nodes",
    )

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)  # no nodes yet: they are added (in order) afterwards
        self._ordered_sets()

    def _ordered_sets(self) -> None:
        for name in self._SETS:
            setattr(self, name, _InsertionOrderedSet(getattr(self, name)))

    def clear(self) -> None:
        super().clear()
        self._ordered_sets()
