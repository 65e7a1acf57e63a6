"""The Area Graph (SPEC section 3): nodes are areas, edges are inclusion and adjacency.

``AreaGraph.build(boxes, image_size)`` takes candidate areas in pixels of the
original image, builds the graph in the 640x480 frame where all thresholds are
defined (x scaled by 640/W, y by 480/H) and returns node boxes in original
pixels again.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, ClassVar, Mapping, Sequence

import numpy as np

from ..config import merge_conf
from ..errors import ConfigError, InputError
from .builder import GraphBuilder
from .completion import complete_graph
from .preprocess import preprocess_boxes

__all__ = ["Node", "AreaGraph", "ORIGINS"]

logger = logging.getLogger(__name__)

ORIGINS = ("segment", "fused", "expanded", "root")


@dataclass(frozen=True)
class Node:
    """One area: ``box`` is ``(x0, y0, x1, y1)`` in original pixels (x1, y1 exclusive).

    ``level`` indexes the size thresholds (sizes measured in the 640x480 frame);
    the root's level is ``len(levels)``, one above the top level.  ``origin``
    says where the area comes from: a segment (after pre-processing), a fused
    or expanded node made by graph completion, or the whole image.
    """

    id: int
    box: tuple[float, float, float, float]
    level: int
    origin: str

    def to_dict(self) -> dict:
        return {"id": self.id, "box": list(self.box), "level": self.level, "origin": self.origin}


def _check_image_size(image_size: Any) -> tuple[float, float]:
    try:
        w, h = (float(v) for v in image_size)
    except (TypeError, ValueError):
        raise InputError(f"image_size must be (width, height), got {image_size!r}",
                         field="image_size") from None
    if not (np.isfinite(w) and np.isfinite(h) and w > 0 and h > 0):
        raise InputError(f"image_size must be positive and finite, got {image_size!r}",
                         field="image_size")
    return w, h


def _check_boxes(boxes: Any, width: float, height: float) -> np.ndarray:
    try:
        arr = np.asarray(boxes, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("boxes must be an N x 4 array of numbers", field="boxes") from None
    if arr.size == 0:
        return np.zeros((0, 4))
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise InputError(f"boxes must be N x 4 (x0, y0, x1, y1), got shape {arr.shape}",
                         field="boxes")
    if not np.all(np.isfinite(arr)):
        raise InputError("boxes must be finite", field="boxes")
    bad = np.flatnonzero((arr[:, 2] <= arr[:, 0]) | (arr[:, 3] <= arr[:, 1]))
    if len(bad):
        raise InputError(f"box {int(bad[0])} is empty or inverted (need x1 > x0, y1 > y0): "
                         f"{arr[bad[0]].tolist()}", field="boxes")
    clipped = np.clip(arr, 0, [width, height, width, height])
    bad = np.flatnonzero((clipped[:, 2] <= clipped[:, 0]) | (clipped[:, 3] <= clipped[:, 1]))
    if len(bad):
        raise InputError(f"box {int(bad[0])} lies outside the {width:g}x{height:g} image: "
                         f"{arr[bad[0]].tolist()}", field="boxes")
    return clipped


class AreaGraph:
    """Nodes, inclusion edges (child -> parent) and adjacency edges of one image.

    Build it with :meth:`build`; rebuild a stored one with :meth:`from_dict`.
    Node ids index :attr:`nodes`; the root (the whole image) is the last node.
    """

    default_conf: ClassVar[Mapping[str, Any]] = MappingProxyType({
        "frame_size": (640, 480),  # paper, implementation details: AG built at 640x480
        "min_size": 80.0 ** 2,  # T_s, paper implementation details
        "max_aspect": 4.0,  # T_r, paper implementation details
        "duplicate_distance": 50.0,  # reference code: mean corner distance < 50 px is a duplicate
        "levels": (80 ** 2, 130 ** 2, 256 ** 2, 390 ** 2, 560 ** 2),  # TL, paper / SPEC 3
        "delta_low": 0.1,  # delta_l, paper / SPEC 3
        "delta_high": 0.8,  # delta_h, paper / SPEC 3
        "seed": 0,  # choice: k-means is seeded so the graph is deterministic
        "kmeans_restarts": 4,  # choice: best of 4 k-means++ starts per k (few orphans per level)
        "kmeans_max_iter": 100,  # choice: Lloyd's converges in a handful of steps here
    })

    def __init__(self, nodes: Sequence[Node], inclusion: Sequence[tuple[int, int]],
                 adjacency: Sequence[tuple[int, int]], image_size: tuple[float, float],
                 levels: Sequence[float]):
        self.nodes: tuple[Node, ...] = tuple(nodes)
        self.image_size = (float(image_size[0]), float(image_size[1]))
        self.levels = tuple(levels)
        n = len(self.nodes)
        if n == 0 or self.nodes[-1].origin != "root":
            raise InputError("an area graph needs the root as its last node", field="nodes")
        for i, node in enumerate(self.nodes):
            if node.id != i or node.origin not in ORIGINS or len(node.box) != 4:
                raise InputError(f"node {i} is malformed: {node!r}",
                                 field="nodes")
        self.inclusion = tuple(sorted({(int(c), int(p)) for c, p in inclusion}))
        self.adjacency = tuple(sorted({(min(int(i), int(j)), max(int(i), int(j)))
                                       for i, j in adjacency}))
        self._parents: list[list[int]] = [[] for _ in range(n)]
        self._children: list[list[int]] = [[] for _ in range(n)]
        self._neighbours: list[list[int]] = [[] for _ in range(n)]
        for c, p in self.inclusion:
            if not (0 <= c < n and 0 <= p < n) or c == p:
                raise InputError(f"inclusion edge ({c}, {p}) is invalid", field="inclusion")
            self._parents[c].append(p)
            self._children[p].append(c)
        for i, j in self.adjacency:
            if not (0 <= i < n and 0 <= j < n) or i == j:
                raise InputError(f"adjacency edge ({i}, {j}) is invalid", field="adjacency")
            self._neighbours[i].append(j)
            self._neighbours[j].append(i)
        for lst in (*self._parents, *self._children, *self._neighbours):
            lst.sort()

    # ------------------------------------------------------------------ building
    @classmethod
    def build(cls, boxes: Any, image_size: Sequence[float],
              conf: Mapping[str, Any] | None = None) -> "AreaGraph":
        """Build the graph of candidate ``boxes`` (N x 4, original pixels) of an image.

        ``image_size`` is ``(width, height)`` of the original image.  Boxes are
        clipped to the image; an empty, inverted or non-finite box, or one fully
        outside the image, is an :class:`~a2pm.errors.InputError`.
        """
        conf = cls._conf(conf)
        width, height = _check_image_size(image_size)
        arr = _check_boxes(boxes, width, height)
        fw, fh = (float(v) for v in conf["frame_size"])
        sx, sy = fw / width, fh / height
        frame_boxes = arr * np.array([sx, sy, sx, sy])
        nodes_frame = preprocess_boxes(frame_boxes, conf["min_size"], conf["max_aspect"],
                                       conf["duplicate_distance"], (fw, fh))
        builder = GraphBuilder(conf["levels"], conf["delta_low"], conf["delta_high"])
        builder.add_initial(nodes_frame, "segment")
        complete_graph(builder, (fw, fh), seed=conf["seed"], restarts=conf["kmeans_restarts"],
                       max_iter=conf["kmeans_max_iter"])
        # The root: parent of every node without a parent in a higher level.
        top = [i for i in range(len(builder)) if not builder.has_higher_parent(i)]
        root = builder.append(np.array([0.0, 0.0, fw, fh]), "root", len(conf["levels"]))
        inclusion = [(c, p) for c in range(root) for p in builder.parents[c]]
        inclusion += [(c, root) for c in top]
        adjacency = [(i, j) for i in range(root) for j in builder.neighbours[i] if i < j]
        limit = np.array([width, height, width, height])
        nodes = []
        for i, (box, level, origin) in enumerate(zip(builder.boxes, builder.levels,
                                                     builder.origins)):
            # Multiply before dividing: 640 * W / 640 is exactly W.
            orig = np.clip(box * limit / np.array([fw, fh, fw, fh]), 0, limit)
            if origin == "root":
                orig = np.array([0.0, 0.0, width, height])
            nodes.append(Node(i, tuple(float(v) for v in orig), int(level), origin))
        graph = cls(nodes, inclusion, adjacency, (width, height), conf["levels"])
        logger.debug("area graph: %d boxes -> %d nodes (%d segments), %d inclusion, "
                     "%d adjacency edges", len(arr), len(nodes), len(nodes_frame),
                     len(graph.inclusion), len(graph.adjacency))
        return graph

    @classmethod
    def _conf(cls, overrides: Mapping[str, Any] | None) -> Mapping[str, Any]:
        conf = merge_conf(cls.default_conf, overrides, owner=cls.__name__)
        levels = conf["levels"]
        if (len(levels) < 1 or any(not np.isfinite(v) or v <= 0 for v in levels)
                or any(b <= a for a, b in zip(levels, levels[1:]))):
            raise ConfigError("levels must be positive and strictly increasing", field="levels")
        if not 0.0 <= conf["delta_low"] < conf["delta_high"] <= 1.0:
            raise ConfigError("need 0 <= delta_low < delta_high <= 1", field="delta_high")
        frame = conf["frame_size"]
        if len(frame) != 2 or any(not np.isfinite(v) or v <= 0 for v in frame):
            raise ConfigError("frame_size must be two positive numbers", field="frame_size")
        for key in ("min_size", "max_aspect", "duplicate_distance"):
            if not np.isfinite(conf[key]) or conf[key] < 0:
                raise ConfigError(f"{key} must be a non-negative number", field=key)
        if conf["max_aspect"] < 1:
            raise ConfigError("max_aspect must be >= 1", field="max_aspect")
        for key in ("kmeans_restarts", "kmeans_max_iter"):
            if conf[key] < 1:
                raise ConfigError(f"{key} must be >= 1", field=key)
        return conf

    # ------------------------------------------------------------------ queries
    @property
    def root(self) -> Node:
        return self.nodes[-1]

    @property
    def root_level(self) -> int:
        return self.root.level

    def __len__(self) -> int:
        return len(self.nodes)

    def _check_id(self, i: int) -> int:
        if not isinstance(i, (int, np.integer)) or not 0 <= i < len(self.nodes):
            raise InputError(f"no node {i!r} (the graph has {len(self.nodes)})", field="node")
        return int(i)

    def parents(self, i: int) -> tuple[int, ...]:
        """Ids of the nodes that include node ``i`` (inclusion edges i -> parent)."""
        return tuple(self._parents[self._check_id(i)])

    def children(self, i: int) -> tuple[int, ...]:
        return tuple(self._children[self._check_id(i)])

    def neighbours(self, i: int) -> tuple[int, ...]:
        """Ids of the nodes joined to ``i`` by an adjacency edge."""
        return tuple(self._neighbours[self._check_id(i)])

    def nodes_at_level(self, level: int) -> tuple[Node, ...]:
        return tuple(n for n in self.nodes if n.level == level)

    def boxes(self) -> np.ndarray:
        """All node boxes, ``N x 4`` float64, original pixels, in id order."""
        return np.array([n.box for n in self.nodes], dtype=np.float64).reshape(-1, 4)

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict:
        return {
            "image_size": list(self.image_size),
            "levels": list(self.levels),
            "root": self.root.id,
            "nodes": [n.to_dict() for n in self.nodes],
            "inclusion": [list(e) for e in self.inclusion],
            "adjacency": [list(e) for e in self.adjacency],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "AreaGraph":
        try:
            nodes = [Node(int(n["id"]), tuple(float(v) for v in n["box"]), int(n["level"]),
                          str(n["origin"])) for n in data["nodes"]]
            return cls(nodes, [tuple(e) for e in data["inclusion"]],
                       [tuple(e) for e in data["adjacency"]], tuple(data["image_size"]),
                       tuple(data["levels"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"not an area graph: {exc}", field="graph") from exc

    def __repr__(self) -> str:
        return (f"AreaGraph({len(self.nodes)} nodes, {len(self.inclusion)} inclusion, "
                f"{len(self.adjacency)} adjacency, image {self.image_size[0]:g}x"
                f"{self.image_size[1]:g})")
