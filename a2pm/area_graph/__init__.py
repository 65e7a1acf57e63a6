"""The Area Graph (SPEC section 3): pre-processing, levels, link prediction, completion.

``AreaGraph.build(boxes, image_size=(W, H))`` turns candidate areas (boxes in
pixels of the original image) into a graph of areas with inclusion and
adjacency edges, a complete tree of inclusion edges under the whole image.
"""

from .clustering import cluster_points, elbow_k, kmeans
from .graph import ORIGINS, AreaGraph, Node

__all__ = ["AreaGraph", "Node", "ORIGINS", "elbow_k", "kmeans", "cluster_points"]
