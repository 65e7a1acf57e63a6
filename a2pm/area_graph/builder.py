"""A growing graph of areas in the 640x480 frame, linked by link prediction."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .boxes import box_sizes
from .links import classify_links, size_levels

__all__ = ["GraphBuilder"]


class GraphBuilder:
    """Nodes (frame boxes, levels, origins) and their inclusion / adjacency edges.

    Every node added is linked to all nodes already present with the same
    rules (``classify_links``), so the edges never depend on the order in which
    Algorithm 1 creates nodes.
    """

    def __init__(self, thresholds: Sequence[float], delta_low: float, delta_high: float):
        self.thresholds = tuple(float(t) for t in thresholds)
        self.delta_low = delta_low
        self.delta_high = delta_high
        self.boxes: list[np.ndarray] = []
        self.levels: list[int] = []
        self.origins: list[str] = []
        self.parents: list[set[int]] = []
        self.children: list[set[int]] = []
        self.neighbours: list[set[int]] = []

    def __len__(self) -> int:
        return len(self.boxes)

    def level_of(self, box: np.ndarray) -> int:
        return int(size_levels(box_sizes(box), self.thresholds)[0])

    def append(self, box: np.ndarray, origin: str, level: int | None = None) -> int:
        """Add a node without linking it (the root, whose edges the caller sets)."""
        self.boxes.append(np.asarray(box, dtype=np.float64).copy())
        self.levels.append(self.level_of(box) if level is None else level)
        self.origins.append(origin)
        self.parents.append(set())
        self.children.append(set())
        self.neighbours.append(set())
        return len(self.boxes) - 1

    def _include(self, child: int, parent: int) -> None:
        self.parents[child].add(parent)
        self.children[parent].add(child)

    def _adjoin(self, i: int, j: int) -> None:
        self.neighbours[i].add(j)
        self.neighbours[j].add(i)

    def add_initial(self, boxes: np.ndarray, origin: str) -> None:
        """Add many nodes and link every pair of them."""
        start = len(self)
        for box in np.asarray(boxes, dtype=np.float64).reshape(-1, 4):
            self.append(box, origin)
        ids = np.arange(start, len(self))
        if len(ids) < 2:
            return
        block = np.stack([self.boxes[i] for i in ids])
        a_in_b, _, adjacent = classify_links(block, block, self.delta_low, self.delta_high)
        for r, c in zip(*np.nonzero(a_in_b)):
            self._include(int(ids[r]), int(ids[c]))
        for r, c in zip(*np.nonzero(np.triu(adjacent, 1))):
            self._adjoin(int(ids[r]), int(ids[c]))

    def add_node(self, box: np.ndarray, origin: str, level: int | None = None) -> int:
        """Add one node and link it to every existing node."""
        others = np.stack(self.boxes) if self.boxes else np.zeros((0, 4))
        new = self.append(box, origin, level)
        if len(others):
            a_in_b, b_in_a, adjacent = classify_links(self.boxes[new][None], others,
                                                      self.delta_low, self.delta_high)
            for j in np.flatnonzero(a_in_b[0]):
                self._include(new, int(j))
            for j in np.flatnonzero(b_in_a[0]):
                self._include(int(j), new)
            for j in np.flatnonzero(adjacent[0]):
                self._adjoin(new, int(j))
        return new

    def has_higher_parent(self, i: int) -> bool:
        return any(self.levels[p] > self.levels[i] for p in self.parents[i])

    def orphans_at(self, level: int) -> list[int]:
        """Nodes of ``level`` without a parent in a higher level (Algorithm 1)."""
        return [i for i, lv in enumerate(self.levels)
                if lv == level and not self.has_higher_parent(i)]
