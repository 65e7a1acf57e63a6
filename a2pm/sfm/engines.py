"""Who does the matching of a batch: this process, a running service, or a Ray cluster.

Every command that turns a pair list into matches (``a2pm match-pairs``, ``a2pm sfm``,
``a2pm map build``) drives one of these engines through the same two steps
(:func:`a2pm.sfm.run.match_pairs`):

1. ``prepare(names, descriptors)``: the per-image work, once per image (features,
   segmentation and area products, through the content-addressed cache), with a
   progress bar of images; with ``descriptors=True`` it gives each image's local
   descriptors for the retrieval pairs.
   An image whose file does not decode is skipped with a warning (its name and reason
   returned beside), never a failed run.
2. ``match(todo, store)``: the pairs, each stored (:class:`~a2pm.sfm._io.PairStore`,
   atomically) as soon as it finishes, with a progress bar of pairs (pairs/s, ETA).

:class:`LocalEngine` runs both on a :class:`~a2pm.pipeline.Pipeline` here;
:class:`ServerEngine` sends the pairs to ``a2pm serve`` (which prepares each image once
itself); :class:`a2pm.sfm.ray_engine.RayEngine` spreads both over a Ray cluster.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..errors import ConfigError, InputError
from ._io import Camera, PairStore
from .match import ImageReader, match_local, match_remote, progress_bar

__all__ = ["ENGINES", "LocalEngine", "ServerEngine", "local_descriptors", "pipeline_stats",
           "prepare_options", "skip"]

ENGINES = ("local", "ray")

log = logging.getLogger(__name__)


def prepare_options(options: Mapping) -> dict:
    """The matching options that :meth:`Pipeline.prepare` takes (not the verification's)."""
    return {k: options[k] for k in ("area", "matcher", "size", "matcher_conf")}


def skip(name: str, exc: InputError) -> str:
    """An image left out of the run, with a warning naming it; the reason."""
    log.warning("skipped image %s: %s", name, exc.message)
    return exc.message


def pipeline_stats(pipeline) -> dict:
    """A pipeline's process and its point matchers' extraction counters (an image prepared
    twice shows in ``extractions``)."""
    out = {"pid": os.getpid(), "extractions": 0, "hits": 0}
    for key, part in pipeline._built.items():
        if key[0] == "matcher":
            out["extractions"] += part.feature_stats["extractions"]
            out["hits"] += part.feature_stats["hits"]
    return out


def local_descriptors(pipeline, image: np.ndarray, options: Mapping) -> np.ndarray:
    """An image's local descriptors at the matching size, as the retrieval index takes them
    (the matcher's whole-image features: a cache hit once :meth:`Pipeline.prepare` ran)."""
    from ..image_io import resize_longer
    pm = pipeline._part("matcher", options["matcher"], options["matcher_conf"])
    if not pm.per_image_features:
        raise ConfigError(f"--retrieval: matcher {options['matcher']!r} has no per-image "
                          "features to index; use a sparse matcher (aliked_lightglue, "
                          "xfeat_lighterglue, xfeat, sift)", field="retrieval")
    feats = pm.features(resize_longer(image, options["size"])[0])
    return np.asarray(feats["descriptors"])


class LocalEngine:
    """This process's pipeline: the images one after the other, then the pairs (its models
    use every core)."""

    name = "local"

    def __init__(self, pipeline, images_dir: Path, options: Mapping,
                 cameras: Mapping[str, Camera] | None, rotations: Sequence[int] = (0,),
                 rotation_min_inliers: int = 15, progress: bool = True):
        self.pipeline, self.options, self.cameras = pipeline, dict(options), cameras
        self.images_dir, self.progress = Path(images_dir), progress
        self.rotations, self.rotation_min_inliers = tuple(rotations), rotation_min_inliers
        self.read = ImageReader(images_dir)

    def prepare(self, names: Sequence[str], descriptors: bool = False
                ) -> tuple[dict[str, np.ndarray] | None, dict[str, str]]:
        opts = prepare_options(self.options)
        out, skipped = ({} if descriptors else None), {}
        with progress_bar(len(names), self.progress, "a2pm: images", "image") as bar:
            for name in names:
                try:
                    image = self.read(name)
                except InputError as exc:  # a file that does not decode
                    skipped[name] = skip(name, exc)
                    bar.update(1)
                    continue
                self.pipeline.prepare(image, **opts)
                if out is not None:
                    out[name] = local_descriptors(self.pipeline, image, self.options)
                bar.update(1)
        return out, skipped

    def match(self, todo: Sequence[tuple[str, str]], store: PairStore) -> int:
        return match_local(self.pipeline, self.images_dir, todo, store, self.cameras,
                           self.options, self.progress, rotations=self.rotations,
                           rotation_min_inliers=self.rotation_min_inliers, read=self.read)

    def stats(self) -> list[dict]:
        return [pipeline_stats(self.pipeline)]

    def close(self) -> None:
        pass


class ServerEngine:
    """A running ``a2pm serve``: the pairs go there, ``workers`` requests in flight (the
    service prepares each image once, by content).  Retrieval's descriptors, which the
    service does not return, come from a local pipeline made when they are asked for."""

    name = "server"

    def __init__(self, server: str, images_dir: Path, options: Mapping,
                 cameras: Mapping[str, Camera] | None, workers: int = 4, progress: bool = True,
                 api_key: str | None = None, pipeline=None):
        self.server, self.images_dir, self.options = server, Path(images_dir), dict(options)
        self.cameras, self.workers, self.progress = cameras, workers, progress
        self.api_key, self._pipeline = api_key, pipeline

    def prepare(self, names: Sequence[str], descriptors: bool = False
                ) -> tuple[dict[str, np.ndarray] | None, dict[str, str]]:
        if not descriptors:
            return None, {}
        if self._pipeline is None:
            from ..cache import Cache
            from ..pipeline import Pipeline
            self._pipeline = Pipeline(cache=Cache())
        local = LocalEngine(self._pipeline, self.images_dir,
                            {**self.options, "area": "none"}, None, progress=self.progress)
        return local.prepare(names, descriptors=True)

    def match(self, todo: Sequence[tuple[str, str]], store: PairStore) -> int:
        return match_remote(self.server, self.images_dir, todo, store, self.cameras,
                            self.options, self.workers, self.progress, self.api_key)

    def stats(self) -> list[dict]:
        return []  # the service's own: GET /metrics

    def close(self) -> None:
        pass
