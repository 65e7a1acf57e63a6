"""Step 4: grow a map with new images (``a2pm map extend``, ``POST /v1/maps/{id}/images``).

Each new image, in the order given, is

1. refused at once when its bytes are those of a database image (``duplicate``, naming
   it) or its name is a database image's (``name_taken``);
2. localized against the map as it stands (:class:`~.localize.Localizer`: retrieval,
   matching with its ``k`` database images, 2D-3D correspondences, the absolute pose), and
   refused with the localizer's reason when it does not localize (``not_localized``);
3. registered in the reconstruction it localized in: its keypoints are its matched points
   merged on the map's grid (:mod:`a2pm.sfm.merge`), each keypoint whose match lands
   (``radius_px``) on a database keypoint with a 3D point observes that point when it
   reprojects within ``max_reprojection_px`` (2 px; one keypoint per point), and that point's
   track takes the database keypoints matched to the same keypoint that had no 3D point;
4. given new 3D points: a keypoint matched to database keypoints without a 3D point is
   triangulated from all those views (kept when in front of every camera, within
   ``max_reprojection_px`` in every view, and seen under ``min_triangulation_angle_deg``
   at least: COLMAP's 1.5 deg);
5. refined: a bundle adjustment of its pose and of every 3D point it observes (each
   point's whole track in the residuals); the database cameras stay fixed, so the map's
   frame, and every pose a client was given in it, does not move; observations beyond
   ``max_reprojection_px`` afterwards are dropped;
6. made part of the map in memory (its keypoints, retrieval descriptor and features), so
   the next new image can retrieve and match it.  Images refused as not localized are
   tried once more after the others were added (``retry``): a new corridor's second photo
   may only see its first.

:func:`extend` writes the grown map as a new folder (atomically: a killed extension leaves
no half-written map) with the manifest's ``extensions`` history; the images refused are
listed with their reasons and never written.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..config import merge_conf
from ..errors import InputError
from .maps import COLMAP_OFFSET, MANIFEST, Map, check_name

__all__ = ["default_conf", "NewImage", "extend", "REFUSALS"]

log = logging.getLogger(__name__)

default_conf = {
    # overrides of a2pm.localize.localize.default_conf for the registration's localization
    # (the same matcher, size, k and thresholds as a query gets by default)
    "localize": {},
    # an observation, a track's new element or a new point's view further than this from its
    # projection is not added (or dropped).  Choice, measured (docs/localization.md, "Maps
    # that grow"): half COLMAP's filter_max_reproj_error (4 px); fountain-P11 extended eight
    # times ends at 0.31 px mean error and 2.05 mm median camera error with 2 px, 0.38 px and
    # 2.45 mm with 4 px (built from scratch: 0.39 px, 2.74 mm)
    "max_reprojection_px": 2.0,
    # COLMAP's min_tri_angle (1.5 deg): a new point seen under a smaller angle is too deep
    # to place
    "min_triangulation_angle_deg": 1.5,
    "refine": True,  # the bundle adjustment of step 5
    # after the last image: one adjustment of the new images, every database image sharing
    # points with them and those points, the map's first two images fixed (its frame and
    # scale stay).  Choice, measured at 4 px (docs/localization.md, "Maps that grow"): the queries'
    # rotation errors through the alignment go from 1.21-1.48x a rebuilt map's to
    # 0.96-1.38x, their positions and the reprojection error do not change
    "refine_region": True,
    "retry": True,   # images not localized are tried again once after the others
}

#: why an image is not added
REFUSALS = ("duplicate", "name_taken", "not_localized")


class NewImage:
    """An image to add: ``name`` (its name in the map), ``data`` (the encoded file's bytes),
    ``K`` (3 x 3 intrinsics, or None: EXIF, else COLMAP's prior, refined)."""

    __slots__ = ("name", "data", "K")

    def __init__(self, name: str, data: bytes, K=None):
        self.name = check_name(name, field="images")
        self.data, self.K = bytes(data), None if K is None else np.asarray(K, np.float64)

    def __repr__(self) -> str:
        return f"NewImage({self.name!r}, {len(self.data)} bytes)"


# ------------------------------------------------------------------------- geometry

def _project(rec, image_id: int, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (COLMAP's convention) of the world points ``X`` in image ``image_id`` and
    whether each is in front of it."""
    im = rec.images[image_id]
    pose = im.cam_from_world()
    cam_pts = X @ np.asarray(pose.rotation.matrix()).T + np.asarray(pose.translation).reshape(3)
    front = cam_pts[:, 2] > 1e-9
    xy = np.full((len(X), 2), np.inf)
    if front.any():
        xy[front] = rec.cameras[im.camera_id].img_from_cam(cam_pts[front], check_cheirality=False)
    return xy, front


def _errors(rec, image_id: int, X: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Reprojection errors (px) of ``X`` against the observations ``xy`` (COLMAP pixels);
    inf behind the camera."""
    proj, front = _project(rec, image_id, np.asarray(X, np.float64).reshape(-1, 3))
    err = np.linalg.norm(proj - np.asarray(xy, np.float64).reshape(-1, 2), axis=1)
    err[~front] = np.inf
    return err


def _observations_of(rec, image_id: int) -> tuple[list[int], list[int]]:
    im = rec.images[image_id]
    idx, pids = [], []
    for i, p in enumerate(im.points2D):
        if p.has_point3D():
            idx.append(i)
            pids.append(int(p.point3D_id))
    return idx, pids


def _image_error(rec, image_id: int) -> float | None:
    """The mean reprojection error (px) of an image's observations."""
    idx, pids = _observations_of(rec, image_id)
    if not pids:
        return None
    im = rec.images[image_id]
    X = np.array([rec.points3D[p].xyz for p in pids])
    xy = np.array([im.points2D[i].xy for i in idx])
    return float(np.mean(_errors(rec, image_id, X, xy)))


def _model_error(rec) -> float | None:
    if not rec.num_points3D():
        return None
    rec.update_point_3d_errors()
    return float(rec.compute_mean_reprojection_error())


# ------------------------------------------------------------------------- one image

class _Registration:
    """Steps 3 to 5 for one localized image in reconstruction ``model`` of ``the_map``."""

    def __init__(self, the_map: Map, model: int, conf: Mapping, radius_px: float, shape):
        self.map, self.rec, self.model = the_map, the_map.models[model], model
        self.shape = tuple(shape[:2])
        self.conf, self.radius = conf, radius_px
        self.ids = {im.name: im.image_id for im in self.rec.images.values() if im.has_pose}

    def keypoints(self, size: int, names, matches):
        """The new image's keypoints (ours: the top-left pixel's centre at 0) and per
        matched database image its (keypoint, database keypoint, confidence) links."""
        from ..sfm.merge import _cells, one_to_one
        names = [n for n in names if n in self.ids and len(matches[n])]
        pts = [np.asarray(matches[n].points0, np.float64).reshape(-1, 2) for n in names]
        if not pts:
            return np.zeros((0, 2)), {}
        scale = size / max(self.shape)
        kps, inverse = _cells(np.concatenate(pts), float(self.map.settings.get("grid_px", 1.0))
                              / scale)
        links, start = {}, 0
        for n, p in zip(names, pts):
            inv = inverse[start:start + len(p)]
            start += len(p)
            tree = self.map.keypoint_tree(n)
            d, j = tree.query(np.asarray(matches[n].points1, np.float64), k=1,
                              distance_upper_bound=self.radius)
            ok = np.isfinite(d)
            if not ok.any():
                continue
            k0, k1 = inv[ok], j[ok]
            conf = np.asarray(matches[n].confidence, np.float64)[ok]
            keep = one_to_one(k0, k1, conf)
            links[n] = (k0[keep], k1[keep])
        return kps, links

    def add(self, name: str, K: np.ndarray, source: str, pose: dict, kps, links) -> dict:
        import pycolmap
        rec, conf = self.rec, self.conf
        thr = float(conf["max_reprojection_px"])
        from .localize import colmap_camera
        cid = max(rec.cameras) + 1 if rec.num_cameras() else 1
        rec.add_camera_with_trivial_rig(colmap_camera(K, source, self.shape[1], self.shape[0],
                                                      cid))
        iid = max(rec.images) + 1 if rec.num_images() else 1
        image = pycolmap.Image(name=name, keypoints=kps + COLMAP_OFFSET, camera_id=cid,
                               image_id=iid)
        rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(pose["R"], np.float64)),
                                 np.asarray(pose["t"], np.float64))
        rec.add_image_with_trivial_frame(image, rigid)
        xy_new = kps + COLMAP_OFFSET
        ids3d = self.map.point3D_ids
        # step 3: observations of existing points, one keypoint per point (the closest)
        cand_k, cand_p = [], []
        unlinked: dict[int, list[tuple[str, int]]] = {}
        for n, (k0, k1) in links.items():
            pid = ids3d[n][self.model][k1]
            has = pid >= 0
            cand_k.append(k0[has])
            cand_p.append(pid[has])
            for a, b in zip(k0[~has], k1[~has]):
                unlinked.setdefault(int(a), []).append((n, int(b)))
        observed: dict[int, int] = {}  # keypoint -> point
        if cand_k:
            from ..sfm.merge import one_to_one
            ck, cp = np.concatenate(cand_k), np.concatenate(cand_p)
            if len(ck):
                X = np.array([rec.points3D[int(p)].xyz for p in cp]).reshape(-1, 3)
                err = _errors(rec, iid, X, xy_new[ck])
                ok = err <= thr
                ck, cp, err = ck[ok], cp[ok], err[ok]
                for i in one_to_one(ck, cp, -err):
                    observed[int(ck[i])] = int(cp[i])
        for k, pid in observed.items():
            rec.add_observation(pid, pycolmap.TrackElement(iid, k))
        # ... and the database keypoints matched to an observing keypoint join its track
        extended = 0
        for k, pid in observed.items():
            for n, j in unlinked.pop(k, []):
                db = self.ids[n]
                if any(e.image_id == db for e in rec.points3D[pid].track.elements):
                    continue
                xy = np.array([rec.images[db].points2D[j].xy])
                if _errors(rec, db, rec.points3D[pid].xyz[None], xy)[0] <= thr and \
                        not rec.images[db].points2D[j].has_point3D():
                    rec.add_observation(pid, pycolmap.TrackElement(db, j))
                    extended += 1
        # step 4: new points from the keypoints matched to database keypoints without one
        added = self._triangulate(iid, xy_new, unlinked)
        before = _image_error(rec, iid)
        if conf["refine"] and rec.images[iid].num_points3D:
            self._refine(iid)
        dropped = self._filter(iid, thr)
        rec.update_point_3d_errors()  # the new points' errors too (the summaries read them)
        return {"image_id": iid, "keypoints": int(len(kps)), "observations": len(observed),
                "tracks_extended": extended, "points_added": added,
                "observations_dropped": dropped,
                "reprojection_error_px": {"before": before, "after": _image_error(rec, iid)}}

    def _triangulate(self, iid: int, xy_new: np.ndarray, unlinked: dict) -> int:
        import pycolmap
        rec = self.rec
        thr = float(self.conf["max_reprojection_px"])
        min_angle = np.deg2rad(float(self.conf["min_triangulation_angle_deg"]))
        new_im = rec.images[iid]
        added = 0
        for k, views in unlinked.items():
            views = [(n, j) for n, j in views
                     if not rec.images[self.ids[n]].points2D[j].has_point3D()]
            if not views:
                continue
            obs = [(iid, k, xy_new[k])] + [(self.ids[n], j, np.asarray(
                rec.images[self.ids[n]].points2D[j].xy)) for n, j in views]
            mats, rays = [], []
            for im_id, _, xy in obs:
                im = rec.images[im_id]
                mats.append(im.cam_from_world().matrix())
                r = rec.cameras[im.camera_id].cam_from_img(np.asarray(xy, np.float64))
                if r is None:
                    break
                ray = np.array([r[0], r[1], 1.0])
                rays.append(ray / np.linalg.norm(ray))
            if len(rays) != len(obs):
                continue
            X = pycolmap.triangulate_multi_view_point(mats, np.array(rays))
            if X is None:
                continue
            X = np.asarray(X, np.float64).reshape(3)
            if not all(_errors(rec, im_id, X[None], xy[None])[0] <= thr for im_id, _, xy in obs):
                continue
            centre = np.asarray(new_im.projection_center())
            angle = max(pycolmap.calculate_triangulation_angle(
                centre, np.asarray(rec.images[im_id].projection_center()), X)
                for im_id, _, _ in obs[1:])
            if angle < min_angle:
                continue
            rec.add_point3D(X, pycolmap.Track([pycolmap.TrackElement(im_id, j)
                                               for im_id, j, _ in obs]))
            added += 1
        return added

    def _refine(self, iid: int) -> None:
        import pycolmap
        rec = self.rec
        config = pycolmap.BundleAdjustmentConfig()
        config.add_image(iid)
        for cid in rec.cameras:
            config.set_constant_cam_intrinsics(cid)
        _, pids = _observations_of(rec, iid)
        for pid in pids:
            config.add_variable_point(pid)
        options = pycolmap.BundleAdjustmentOptions()
        options.refine_focal_length = False
        options.refine_principal_point = False
        options.refine_extra_params = False
        options.print_summary = False
        pycolmap.create_default_bundle_adjuster(options, config, rec).solve()

    def _filter(self, iid: int, thr: float) -> int:
        return self._filter_image(self.rec, iid, thr)

    @staticmethod
    def _filter_image(rec, iid: int, thr: float) -> int:
        """Drop the observations of the new image's points that reproject beyond ``thr``
        (every element of their tracks, judged per image at once)."""
        _, pids = _observations_of(rec, iid)
        rows: dict[int, list[tuple[int, int]]] = {}  # image -> (point, keypoint)
        for pid in pids:
            for e in rec.points3D[pid].track.elements:
                rows.setdefault(e.image_id, []).append((pid, e.point2D_idx))
        bad = []
        for image_id, obs in rows.items():
            im = rec.images[image_id]
            X = np.array([rec.points3D[p].xyz for p, _ in obs])
            xy = np.array([im.points2D[j].xy for _, j in obs])
            err = _errors(rec, image_id, X, xy)
            bad += [(image_id, j, p) for (p, j), e in zip(obs, err) if not e <= thr]
        dropped = 0
        for image_id, j, pid in bad:
            if rec.exists_point3D(pid) and rec.images[image_id].points2D[j].has_point3D():
                rec.delete_observation(image_id, j)
                dropped += 1
        return dropped


def _refine_region(rec, new_ids: Sequence[int], thr: float) -> None:
    """The final adjustment (``refine_region``): the new images, the database images that
    share points with them, and the points those observe; every other image constant, and
    the two first-registered images too when fewer than two stay outside (the gauge)."""
    import pycolmap
    new = set(new_ids)
    region = set(new)
    for iid in new:
        for pid in _observations_of(rec, iid)[1]:
            region |= {e.image_id for e in rec.points3D[pid].track.elements}
    config = pycolmap.BundleAdjustmentConfig()
    for iid in sorted(region):
        config.add_image(iid)
    for cid in rec.cameras:
        config.set_constant_cam_intrinsics(cid)
    outside = [i for i in rec.reg_image_ids() if i not in region]
    if len(outside) < 2:
        old = sorted(i for i in region if i not in new)
        for iid in old[:2 - len(outside)]:
            config.set_constant_rig_from_world_pose(rec.images[iid].frame_id)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_principal_point = False
    options.refine_extra_params = False
    options.print_summary = False
    pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
    for iid in sorted(new):
        _Registration._filter_image(rec, iid, thr)
    rec.update_point_3d_errors()


# ------------------------------------------------------------------------- the extension

def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def extend(map_path: str | os.PathLike, images: Sequence[NewImage], out: str | os.PathLike,
           conf: Mapping | None = None, pipeline=None, progress: bool = False) -> dict:
    """Add ``images`` to the map at ``map_path`` and write the grown map to ``out`` (which
    may be ``map_path`` itself: replaced atomically).  Nothing is written when no image is
    added.  Returns ``{"added": [...], "refused": [...], "n_images", "points_added",
    "reprojection_error_px": {"before", "after"} (the reconstructions' mean),
    "seconds", "written"}``; each added image's row has its reconstruction, pose inliers,
    keypoints, observations, tracks extended, points added and its own reprojection error
    before and after the refinement; each refused one its ``reason`` (:data:`REFUSALS`) and
    ``message``."""
    from ..image_io import decode_image
    from .localize import Localizer
    t0 = time.perf_counter()
    conf = merge_conf(default_conf, conf, owner="map extend")
    the_map = Map.load(map_path)
    loc = Localizer(the_map, conf["localize"], pipeline)
    known = {entry["sha256"]: rel.split("/", 1)[1]
             for rel, entry in the_map.manifest["files"].items() if rel.startswith("images/")}
    names = set(the_map.names)
    before = [_model_error(rec) for rec in the_map.models]
    added, refused, pending, seen, decoded = [], [], [], {}, {}
    for im in images:
        digest = _digest(im.data)
        if digest in known or digest in seen:
            other = known.get(digest) or seen[digest]
            refused.append({"name": im.name, "reason": "duplicate",
                            "message": f"{im.name}: the same bytes as the map's image {other}"})
        elif im.name in names or im.name in {v for v in seen.values()}:
            refused.append({"name": im.name, "reason": "name_taken",
                            "message": f"{im.name}: the map has an image of this name; "
                                       "rename it"})
        else:
            # decoded once (a non-image fails the whole call before any work)
            decoded[im.name] = decode_image(im.data, field=f"images ({im.name})")
            seen[digest] = im.name
            pending.append(im)
    from tqdm.auto import tqdm
    bar = tqdm(total=len(pending), desc="a2pm map extend", unit="image", disable=not progress)
    failed: list = []
    for attempt in range(2 if conf["retry"] else 1):
        failed, done = [], len(added)
        for im in pending:
            row = _add_one(loc, im, decoded[im.name], conf)
            if row["localized"]:
                added.append(row)
                bar.update(1)
            else:
                failed.append((im, row))
        if not failed or len(added) == done:  # nothing new to see: no second try
            break
        pending = [im for im, _ in failed]
    if added and conf["refine"] and conf["refine_region"]:
        for model in sorted({r["model"] for r in added}):
            _refine_region(the_map.models[model],
                           [r["image_id"] for r in added if r["model"] == model],
                           float(conf["max_reprojection_px"]))
    for im, row in failed:
        bar.update(1)
        refused.append({"name": im.name, "reason": "not_localized",
                        "message": f"{im.name}: not localized: {row['why']}"})
    bar.close()
    written = False
    if added:
        _write(the_map, Path(out), {im.name: im for im in images}, added, before)
        written = True
    after = [_model_error(rec) for rec in the_map.models]
    return {"added": [{k: v for k, v in r.items() if k not in ("localized", "why")}
                      for r in added],
            "refused": refused, "n_images": len(the_map.names),
            "points_added": int(sum(r["points_added"] for r in added)),
            "reprojection_error_px": {"before": _mean(before, the_map),
                                      "after": _mean(after, the_map)},
            "seconds": round(time.perf_counter() - t0, 3), "written": written}


def _mean(errors, the_map) -> float | None:
    """The observations-weighted mean over the reconstructions."""
    pairs = [(e, rec.compute_num_observations()) for e, rec in zip(errors, the_map.models)
             if e is not None]
    total = sum(n for _, n in pairs)
    return round(sum(e * n for e, n in pairs) / total, 4) if total else None


def _add_one(loc, im: NewImage, img: np.ndarray, conf: Mapping) -> dict:
    """Localize ``im`` against the map as it stands and register it (steps 2 to 6)."""
    from ..image_io import resize_longer
    t0 = time.perf_counter()
    q = loc._query(img, K=im.K, exif=im.data)
    ans = loc._answer(q)
    if not ans["localized"]:
        return {"localized": False, "why": ans["reason"]}
    the_map = loc.map
    model = int(ans["model"])
    reg = _Registration(the_map, model, conf, float(loc.conf["radius_px"]), q["shape"])
    kps, links = reg.keypoints(int(loc.conf["size"]), q["names"], q["matches"])
    row = reg.add(im.name, np.asarray(ans["K"]), ans["intrinsics_source"], ans["cam_from_world"],
                  kps, links)
    small = resize_longer(img, int(the_map.index.features["size"]))[0]
    feats = {k: np.asarray(v) for k, v in loc.retrieval_matcher.features(small).items()}
    the_map.grow(im.name, model, img, the_map.index.describe(feats["descriptors"]))
    return {"localized": True, "name": im.name, "model": model, "inliers": ans["inliers"],
            "intrinsics_source": ans["intrinsics_source"], **row,
            "seconds": {"localize": ans["timings"]["total"],
                        "register": round(time.perf_counter() - t0 - ans["timings"]["total"], 4)},
            "_features": feats}


def _write(the_map: Map, out: Path, sources: Mapping[str, NewImage], added: list,
           before: list) -> None:
    """The grown map as a new folder at ``out`` (atomically)."""
    from ..atomic import atomic_path
    from .maps import _manifest_files, _model_keypoints, _model_summary, _write_keypoints
    old = the_map.path
    new_names = [r["name"] for r in added]
    with atomic_path(out) as staging:
        staging.mkdir()
        for name in the_map.names:
            target = staging / "images" / name
            target.parent.mkdir(parents=True, exist_ok=True)
            if name in sources and name in new_names:
                target.write_bytes(sources[name].data)
            else:
                try:
                    os.link(old / "images" / name, target)
                except OSError:
                    shutil.copyfile(old / "images" / name, target)
        for m, rec in enumerate(the_map.models):
            (staging / "models" / str(m)).mkdir(parents=True)
            rec.write(str(staging / "models" / str(m)))
        keypoints, ids = _model_keypoints(the_map.models)
        _write_keypoints(staging / "keypoints.h5", keypoints, ids)
        the_map.index.save(staging / "retrieval.npz")
        manifest = json.loads((old / MANIFEST).read_text(encoding="utf-8"))
        if manifest.get("features") and (old / "features.h5").is_file():
            import h5py
            shutil.copyfile(old / "features.h5", staging / "features.h5")
            with h5py.File(staging / "features.h5", "a") as f:
                for r in added:
                    g = f.create_group(r["name"])
                    for key, value in r["_features"].items():
                        g.create_dataset(key, data=np.asarray(value))
        for r in added:
            r.pop("_features", None)
        now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        manifest.update(
            images=sorted(keypoints),
            models=[_model_summary(m, rec) for m, rec in enumerate(the_map.models)],
            modified=now, files=_manifest_files(staging, reuse={
                rel: entry for rel, entry in manifest["files"].items()
                if rel.startswith("images/")}))  # linked to the old, checked at load
        manifest.setdefault("extensions", []).append({
            "time": now, "images_added": new_names,
            "points_added": int(sum(r["points_added"] for r in added)),
            "reprojection_error_px": {"before": _mean(before, the_map),
                                      "after": _mean([_model_error(r) for r in the_map.models],
                                                     the_map)}})
        (staging / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")


def read_new_images(folder: str | os.PathLike, cameras=None) -> list[NewImage]:
    """Every image of ``folder`` (sorted names, as :func:`a2pm.sfm.pairs.list_images`), with K
    from ``cameras`` (one or more ``cameras.jsonl``) when given."""
    from ..sfm import pairs as pairs_step
    from .maps import read_camera_files
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"--images: no such folder: {folder}", field="images")
    names = pairs_step.list_images(folder)
    if not names:
        raise InputError(f"--images: no image in {folder}", field="images")
    cams = read_camera_files(cameras, folder, names) if cameras else {}
    return [NewImage(n, (folder / n).read_bytes(), cams[n].K if n in cams else None)
            for n in names]
