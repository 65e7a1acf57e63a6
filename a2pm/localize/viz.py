"""Step 5 (for a person): pictures of a query's matches to its database images.

``a2pm localize --viz DIR`` writes, for each query that run tries (localized or not), one
PNG per database image it was matched with::

    DIR/<query name>/<rank>_<database image name>.png

``rank``: the database image's place in the retrieval (1 = most similar; those added by
covisibility follow).  Each picture is :func:`a2pm.viz.draw_match` of the query (left) and the
database image (right), with a first line of text saying what the localizer made of the pair:
its retrieval score, its 2D-3D correspondences and PnP inliers, and the query's outcome.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

import numpy as np

__all__ = ["picture_path", "draw_query", "write_query"]


def _parts(name: str) -> list[str]:
    """A name's folders and file, without a root, ``.`` or ``..`` (so it stays inside DIR)."""
    return [p for p in name.replace("\\", "/").split("/") if p not in ("", ".", "..")]


def picture_path(out_dir: str | os.PathLike, query: str, rank: int, db_name: str) -> Path:
    """Where the picture of ``query`` with its ``rank``-th database image ``db_name`` goes
    (a query's folders are kept, a database image's joined by ``__``)."""
    return Path(out_dir).joinpath(*(_parts(query) or ["query"]),
                                  f"{rank}_{'__'.join(_parts(db_name))}.png")


def draw_query(query_image: np.ndarray, result: Mapping, results: Mapping, map) -> list:
    """``[(rank, db name, RGB picture)]``: the query with each database image it was matched
    with (``results``: :meth:`~a2pm.localize.Localizer.localize_matches`'s match results by
    name, ``result`` its answer), in retrieval order."""
    from ..viz import draw_match
    per_db = {d["name"]: d for d in result["db_images"]}
    outcome = (f"query localized: {result['inliers']} PnP inliers, model {result['model']}"
               if result["localized"] else f"query not localized: {result['reason']}")
    out = []
    for rank, entry in enumerate(result["retrieved"], start=1):
        name = entry["name"]
        if name not in results:
            continue
        d = per_db.get(name, {})
        score = "covisible" if entry["score"] is None else f"score {entry['score']:.3f}"
        note = (f"database {name} (retrieval rank {rank}, {score}): "
                f"{d.get('correspondences', 0)} 2D-3D correspondences, "
                f"{d.get('inliers', 0)} PnP inliers; {outcome}")
        out.append((rank, name, draw_match(query_image, map.image(name), results[name],
                                           notes=[note])))
    return out


def write_query(out_dir: str | os.PathLike, query: str, query_image: np.ndarray,
                result: Mapping, results: Mapping, map) -> list[Path]:
    """Write :func:`draw_query`'s pictures of ``query`` under ``out_dir``; their paths."""
    import cv2

    from ..atomic import atomic_path
    paths = []
    for rank, name, picture in draw_query(query_image, result, results, map):
        path = picture_path(out_dir, query, rank, name)
        ok, buf = cv2.imencode(".png", cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
        if not ok:
            raise OSError(f"cannot encode the picture of {query} with {name}")
        with atomic_path(path) as tmp:  # a killed run leaves no half-written picture
            tmp.write_bytes(buf.tobytes())
        paths.append(path)
    return paths
