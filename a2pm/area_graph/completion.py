"""Graph completion (paper appendix, Algorithm 1).

For each level from the lowest up: collect the orphans (no parent in a higher
level), cluster their centres with k-means (k by the elbow rule), fuse every
cluster of >= 2 orphans into one new node (their outer box; SPEC section 3)
and expand every single orphan to the minimum size of the next level.  New
nodes are linked to all others by link prediction and take the level their
size reaches, where the next rounds pick them up.  Orphans of the top level
that can be reached in the frame become children of the root (graph.py).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from .boxes import box_centres, expand_box, union_box
from .builder import GraphBuilder
from .clustering import cluster_points

__all__ = ["complete_graph"]

logger = logging.getLogger(__name__)


def complete_graph(graph: GraphBuilder, frame: tuple[float, float], seed: int,
                   restarts: int, max_iter: int) -> None:
    """Add fused and expanded nodes to ``graph`` (in place) until every level is done."""
    width, height = frame
    frame_area = width * height
    thresholds = graph.thresholds
    for level in range(len(thresholds) - 1):
        target = thresholds[level + 1]
        if target > frame_area:
            # The next level cannot exist in the frame (560^2 > 640*480): the
            # orphans of this level are the root's children.
            break
        orphans = graph.orphans_at(level)
        if not orphans:
            continue
        labels = cluster_points(box_centres(np.stack([graph.boxes[i] for i in orphans])),
                                seed=seed + level, restarts=restarts, max_iter=max_iter)
        side = math.sqrt(target)
        for label in range(int(labels.max()) + 1):
            # A node of this cluster may have gained a parent from a node made
            # for an earlier cluster; it needs nothing more.
            members = [orphans[m] for m in np.flatnonzero(labels == label)
                       if not graph.has_higher_parent(orphans[m])]
            if not members:
                continue
            made = []
            if len(members) >= 2:
                box = union_box(np.stack([graph.boxes[i] for i in members]))
                if graph.level_of(box) <= level:
                    # The outer box stayed in this level (heavily overlapping
                    # members): expand it so it can be their parent.
                    box = expand_box(box, side, width, height)
                if _box_area(box) < frame_area * (1 - 1e-9):
                    made.append((box, "fused", members))
                else:
                    # The outer box is the whole image, i.e. the root: expand
                    # the members one by one instead (choice: keeps a hierarchy
                    # under the root and no second node of the root's size).
                    made += [(expand_box(graph.boxes[i], side, width, height), "expanded", [i])
                             for i in members]
            else:
                made.append((expand_box(graph.boxes[members[0]], side, width, height),
                             "expanded", members))
            for box, origin, of in made:
                if graph.level_of(box) <= level or _box_area(box) >= frame_area * (1 - 1e-9):
                    logger.debug("completion: %s box %s cannot leave level %d", origin, box, level)
                    continue
                new = graph.add_node(box, origin)
                logger.debug("completion: level %d, %s node %d at level %d for %s", level,
                             origin, new, graph.levels[new], of)


def _box_area(box: np.ndarray) -> float:
    return float((box[2] - box[0]) * (box[3] - box[1]))
