"""Step 2: image retrieval from the local features the matcher already computes.

No downloaded weights: a map's global descriptor is VLAD (Jégou et al. 2010) over a
codebook fit (k-means) on the map's own local descriptors, the features that the
map's point matcher extracted to build it.  Per image:

1. every local descriptor is assigned to its nearest codeword; the residuals are
   summed per codeword (``n_clusters x D``);
2. signed square root (power normalisation, Jégou et al. 2012: fewer bursts), each
   codeword's row L2-normalised (intra-normalisation, Arandjelović & Zisserman 2013),
   the whole vector L2-normalised;
3. projected to ``dim`` dimensions by a fixed random Gaussian matrix (seeded, Johnson-
   Lindenstrauss; no training, so it works on a 4-image map as on a 100k-image one) and
   L2-normalised again, so the index is ``N x dim`` float16 on disk, float32 in memory.

A query is scored against every database image by one matrix-vector product (cosine
similarity) and the ``k`` best are returned; :func:`widen` then adds, per retrieved
image, its most covisible database images (3D points in common in the map).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ..config import merge_conf
from ..errors import ConfigError, InputError

__all__ = ["default_conf", "RetrievalIndex", "vlad", "fit_codebook", "widen",
           "covisibility_counts"]

log = logging.getLogger(__name__)

default_conf = {
    # choice (Jégou et al. use 16-256 words); measured with 32 on the three-scene Strecha
    # map (docs/localization.md): every query's top 5 holds its own scene's images,
    # retrieval recall@5 0.99
    "n_clusters": 32,
    # choice: 1024 of the 32 x 128 dimensions (Johnson-Lindenstrauss: cosines kept within
    # ~1/sqrt(1024) = 0.03); measured: a 100k-image index is 205 MB on disk (float16) and
    # 70 ms a query to search on 2 CPU cores (a2pm bench retrieval)
    "dim": 1024,
    "max_fit_descriptors": 100_000,  # choice: k-means on a sample, seconds on 2 cores
    "kmeans_iterations": 25,         # choice: the codebook's inertia settles by ~15
    "seed": 0,                       # choice: the same map gives the same index
}

#: bump when the descriptor's definition changes: an index of older code is refused
VERSION = 1


def fit_codebook(descriptors: Sequence[np.ndarray], n_clusters: int, max_descriptors: int,
                 iterations: int, seed: int) -> np.ndarray:
    """k-means (k-means++ start) on a sample of the stacked local descriptors: the codebook
    ``n_clusters x D`` float32."""
    from scipy.cluster.vq import kmeans2

    stacked = np.concatenate([np.asarray(d, np.float32).reshape(len(d), -1)
                              for d in descriptors if len(d)])
    if len(stacked) < n_clusters:
        raise InputError(f"retrieval: {len(stacked)} local descriptors in the map, fewer than "
                         f"its {n_clusters} codewords", field="images")
    rng = np.random.default_rng(seed)
    if len(stacked) > max_descriptors:
        stacked = stacked[rng.choice(len(stacked), max_descriptors, replace=False)]
    centres, _ = kmeans2(stacked.astype(np.float64), n_clusters, iter=iterations,
                         minit="++", seed=np.random.default_rng(seed))
    return centres.astype(np.float32)


def _projection(in_dim: int, dim: int | None, seed: int) -> np.ndarray | None:
    """The fixed projection: ``RandomState(seed)`` (numpy keeps its stream unchanged across
    versions), Gaussian, scaled by 1/sqrt(dim).  None when no reduction is asked."""
    if dim is None or dim >= in_dim:
        return None
    return (np.random.RandomState(seed).standard_normal((in_dim, dim)) / np.sqrt(dim)
            ).astype(np.float32)


def vlad(descriptors: np.ndarray, codebook: np.ndarray,
         projection: np.ndarray | None = None) -> np.ndarray:
    """One image's global descriptor (float32, unit length) from its local descriptors."""
    k, D = codebook.shape
    d = np.asarray(descriptors, np.float32)
    d = d.reshape(0, D) if d.size == 0 else d.reshape(len(d), -1)
    out = np.zeros((k, D), np.float32)
    if len(d):
        if d.shape[1] != D:
            raise InputError(f"retrieval: local descriptors of {d.shape[1]} dimensions, the "
                             f"codebook's are {D}", field="image")
        # nearest codeword by squared distance |d|^2 - 2 d.c + |c|^2 (|d|^2 is constant per row)
        assign = np.argmin((codebook ** 2).sum(1)[None] - 2.0 * d @ codebook.T, axis=1)
        np.add.at(out, assign, d - codebook[assign])
    out = np.sign(out) * np.sqrt(np.abs(out))
    norms = np.linalg.norm(out, axis=1, keepdims=True)
    out = np.divide(out, norms, out=np.zeros_like(out), where=norms > 0).reshape(-1)
    if projection is not None:
        out = out @ projection
    n = np.linalg.norm(out)
    return out / n if n > 0 else out


@dataclass
class RetrievalIndex:
    """Global descriptors of a map's database images and what made them.

    ``names``: the database images, in the order of the rows of ``descriptors``
    (``N x dim`` float32, unit rows); ``codebook``: ``n_clusters x D``; ``features``:
    the local features the descriptors come from (``matcher``, ``matcher_conf``,
    ``size``: the longer side the image was resized to); ``conf``: the settings above.
    """

    names: list[str]
    descriptors: np.ndarray
    codebook: np.ndarray
    features: dict
    conf: dict
    projection: np.ndarray | None = None

    @classmethod
    def fit(cls, local: Mapping[str, np.ndarray], features: dict,
            conf: Mapping | None = None) -> "RetrievalIndex":
        """The index of the images of ``local`` (name -> local descriptors ``M x D``)."""
        conf = dict(merge_conf(default_conf, conf, owner="retrieval"))
        if not isinstance(conf["n_clusters"], int) or conf["n_clusters"] < 1:
            raise ConfigError(f"n_clusters must be a positive whole number, got "
                              f"{conf['n_clusters']!r}", field="n_clusters")
        if conf["dim"] is not None and (not isinstance(conf["dim"], int) or conf["dim"] < 1):
            raise ConfigError(f"dim must be a positive whole number or None, got {conf['dim']!r}",
                              field="dim")
        names = sorted(local)
        if not names:
            raise InputError("retrieval: no database image to index", field="images")
        codebook = fit_codebook([local[n] for n in names], conf["n_clusters"],
                                conf["max_fit_descriptors"], conf["kmeans_iterations"],
                                conf["seed"])
        projection = _projection(codebook.size, conf["dim"], conf["seed"])
        desc = np.stack([vlad(local[n], codebook, projection) for n in names]) if names else \
            np.zeros((0, codebook.size), np.float32)
        return cls(names, desc.astype(np.float32), codebook, dict(features), conf, projection)

    def describe(self, descriptors: np.ndarray) -> np.ndarray:
        """The global descriptor of a query from its local descriptors."""
        return vlad(descriptors, self.codebook, self.projection)

    def search(self, query: np.ndarray, k: int,
               exclude: Sequence[str] = ()) -> list[tuple[str, float]]:
        """The ``k`` database images most similar to the global descriptor ``query``, best
        first, as ``(name, cosine similarity)``; names in ``exclude`` are skipped."""
        if k < 1 or not len(self.names):
            return []
        scores = self.descriptors @ np.asarray(query, np.float32)
        if exclude:
            drop = [i for i, n in enumerate(self.names) if n in set(exclude)]
            scores[drop] = -np.inf
        k = min(k, len(self.names))
        top = np.argpartition(-scores, k - 1)[:k] if k < len(scores) else np.arange(len(scores))
        top = top[np.argsort(-scores[top], kind="stable")]
        return [(self.names[i], float(scores[i])) for i in top if np.isfinite(scores[i])]

    # -- files ---------------------------------------------------------------------------
    def save(self, path) -> None:
        """``retrieval.npz``: names, descriptors (float16), codebook, settings as JSON."""
        import json
        with open(path, "wb") as f:
            np.savez(f, names=np.array(self.names, dtype=str),
                     descriptors=self.descriptors.astype(np.float16), codebook=self.codebook,
                     meta=np.array(json.dumps({"version": VERSION, "conf": self.conf,
                                               "features": self.features})))

    @classmethod
    def load(cls, path) -> "RetrievalIndex":
        import json
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                names = [str(n) for n in z["names"]]
                desc = z["descriptors"].astype(np.float32)
                codebook = z["codebook"].astype(np.float32)
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(f"retrieval index {path}: unreadable ({exc})", field="map") from None
        if meta.get("version") != VERSION:
            raise InputError(f"retrieval index {path}: version {meta.get('version')}, this "
                             f"a2pm reads {VERSION}; rebuild the map", field="map")
        conf = meta["conf"]
        return cls(names, desc, codebook, meta["features"], conf,
                   _projection(codebook.size, conf["dim"], conf["seed"]))


def covisibility_counts(tracks: Sequence[Sequence[str]]) -> dict[str, dict[str, int]]:
    """Per image, the images it shares 3D points with and how many (``tracks``: the image
    names of each 3D point)."""
    out: dict[str, dict[str, int]] = {}
    for names in tracks:
        names = sorted(set(names))
        for i, a in enumerate(names):
            row = out.setdefault(a, {})
            for b in names[i + 1:]:
                row[b] = row.get(b, 0) + 1
                out.setdefault(b, {})[a] = out[b].get(a, 0) + 1
    return out


def widen(retrieved: Sequence[str], covisibility: Mapping[str, Mapping[str, int]],
          per_image: int) -> list[str]:
    """``retrieved`` followed by, for each of them in order, its ``per_image`` most
    covisible database images not already in the list."""
    out = list(retrieved)
    seen = set(out)
    for name in retrieved:
        neighbours = sorted(covisibility.get(name, {}).items(), key=lambda kv: (-kv[1], kv[0]))
        added = 0
        for other, _ in neighbours:
            if added >= per_image:
                break
            if other not in seen:
                out.append(other)
                seen.add(other)
                added += 1
    return out
