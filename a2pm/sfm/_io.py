"""Files of an SfM folder: the cameras file, the per-pair match store, the settings.

Everything a2pm writes into ``OUT_DIR`` goes through :mod:`a2pm.atomic` (a
temporary name beside its target, flushed, then renamed into place), so a killed
run leaves finished files and no half-written one.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping

import numpy as np

from ..atomic import TMP_PREFIX, atomic_path, write_text_atomic
from ..errors import ConfigError, InputError
from ..geometry import check_intrinsics

__all__ = ["write_pairs_file", "Camera", "read_cameras",
           "read_camera_lines", "PairRecord",
           "PairStore", "check_settings", "OUTPUTS"]

#: what a2pm writes into OUT_DIR besides settings.json (``--overwrite`` removes these)
OUTPUTS = ("pairs", "pairs.txt", "database.db", "features.h5", "matches.h5", "model",
           "summary.json")


def write_pairs_file(path: str | os.PathLike, pairs) -> Path:
    """A pairs file as hloc and COLMAP read it: one ``name0 name1`` a line."""
    return write_text_atomic(path, "".join(f"{a} {b}\n" for a, b in pairs))


# ----------------------------------------------------------------------------- cameras

@dataclass(frozen=True)
class Camera:
    """One image's intrinsics (``K``, pixels of the image file) and, when the file gives
    them, its ground-truth pose ``R``, ``t`` (world -> camera, ``x_cam = R X + t``)."""

    width: int
    height: int
    K: np.ndarray
    R: np.ndarray | None = None
    t: np.ndarray | None = None

    @property
    def center(self) -> np.ndarray | None:
        return None if self.R is None else -self.R.T @ self.t


def read_cameras(path: str | os.PathLike, images_dir: str | os.PathLike,
                 names: list[str]) -> dict[str, Camera]:
    """``cameras.jsonl`` (one JSON object a line: ``image`` relative to the file's folder,
    ``width``, ``height``, ``K``, optionally ``R`` and ``t``), keyed by the image names of
    ``images_dir`` that it covers.  A malformed line raises with its line number."""
    by_image = read_camera_lines(path)
    root = Path(images_dir).resolve()
    out: dict[str, Camera] = {}
    for n in names:
        cam = by_image.get((root / n).resolve())
        if cam is not None:
            out[n] = cam
    missing = [n for n in names if n not in out]
    if missing:
        raise InputError(f"--cameras: {path} has no line for {len(missing)} image(s) of the "
                         f"folder, e.g. {missing[0]!r}", field="cameras")
    return out


def read_camera_lines(path: str | os.PathLike) -> dict[Path, Camera]:
    """Every line of a ``cameras.jsonl``, keyed by the resolved path of its image."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"--cameras: cannot read {path}: {exc}", field="cameras") from None
    out: dict[Path, Camera] = {}
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        where = f"{path} line {number}"
        try:
            row = json.loads(line)
            image = (path.parent / row["image"]).resolve()
            width, height = int(row["width"]), int(row["height"])
            K = check_intrinsics(row["K"], "K")
            R = t = None
            if row.get("R") is not None or row.get("t") is not None:
                R = np.asarray(row["R"], dtype=np.float64).reshape(3, 3)
                t = np.asarray(row["t"], dtype=np.float64).reshape(3)
                if not (np.isfinite(R).all() and np.isfinite(t).all()):
                    raise ValueError("R or t holds non-finite values")
        except (ValueError, KeyError, TypeError, InputError) as exc:
            msg = exc.message if isinstance(exc, InputError) else (
                f"missing key {exc}" if isinstance(exc, KeyError) else str(exc))
            raise InputError(f"{where}: {msg}", field="cameras") from None
        if width < 1 or height < 1:
            raise InputError(f"{where}: width and height must be positive", field="cameras")
        out[image] = Camera(width, height, K, R, t)
    return out


def cameras_digest(cameras: Mapping[str, Camera] | None) -> str | None:
    if not cameras:
        return None
    h = hashlib.blake2b(digest_size=16)
    for name in sorted(cameras):
        c = cameras[name]
        h.update(json.dumps([name, c.width, c.height, np.round(c.K, 9).tolist()]).encode())
    return h.hexdigest()


# --------------------------------------------------------------------- the pair store

@dataclass(frozen=True)
class PairRecord:
    """One matched pair as stored: matches in pixels of the original images (x right,
    y down, top-left pixel centre at (0, 0)), ``inliers`` of the two-view model,
    ``model`` ``"E"`` (``E``, ``R``, ``t``: X1 = R X0 + t), ``"F"`` (``F``) or ``"none"``."""

    name0: str
    name1: str
    points0: np.ndarray
    points1: np.ndarray
    confidence: np.ndarray
    inliers: np.ndarray
    model: str = "none"
    F: np.ndarray | None = None
    E: np.ndarray | None = None
    R: np.ndarray | None = None
    t: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points0)


class PairStore:
    """``OUT_DIR/pairs/``: one ``.npz`` per matched pair, written atomically.

    A pair is done when its file exists; a resumed run skips it.  The file name is
    a digest of the two names (any characters are safe), the names are inside.
    """

    def __init__(self, out_dir: str | os.PathLike):
        self.dir = Path(out_dir) / "pairs"

    def path(self, name0: str, name1: str) -> Path:
        digest = hashlib.blake2b(f"{name0}\0{name1}".encode(), digest_size=12).hexdigest()
        return self.dir / f"{digest}.npz"

    def has(self, name0: str, name1: str) -> bool:
        return self.path(name0, name1).is_file()

    def write(self, rec: PairRecord) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        arrays = {"names": np.array([rec.name0, rec.name1]), "model": np.array(rec.model),
                  "points0": np.asarray(rec.points0, np.float64).reshape(-1, 2),
                  "points1": np.asarray(rec.points1, np.float64).reshape(-1, 2),
                  "confidence": np.asarray(rec.confidence, np.float64).reshape(-1),
                  "inliers": np.asarray(rec.inliers, bool).reshape(-1)}
        for key in ("F", "E", "R", "t"):
            if getattr(rec, key) is not None:
                arrays[key] = np.asarray(getattr(rec, key), np.float64)
        with atomic_path(self.path(rec.name0, rec.name1), suffix=".npz") as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)

    def read(self, name0: str, name1: str) -> PairRecord:
        path = self.path(name0, name1)
        try:
            with np.load(path, allow_pickle=False) as z:
                names = [str(x) for x in z["names"]]
                if names != [name0, name1]:
                    raise ValueError(f"holds the pair {names}")
                extra = {k: z[k] for k in ("F", "E", "R", "t") if k in z.files}
                return PairRecord(name0, name1, z["points0"], z["points1"], z["confidence"],
                                  z["inliers"], str(z["model"]), **extra)
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(f"{path}: unreadable stored matches of {name0} {name1} ({exc}); "
                             "delete the file to redo the pair", field="out") from None

    def clear(self) -> None:
        if self.dir.is_dir():
            shutil.rmtree(self.dir)

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """The folder's writer lock (``OUT_DIR/.lock``, ``flock``: the kernel frees it when
        its holder dies, however it dies).  A second run on the same folder is refused at
        once; a run that takes it removes the temporary files a killed run left."""
        from ..locks import Busy, exclusive
        with contextlib.ExitStack() as stack:
            try:
                stack.enter_context(exclusive(self.dir.parent / ".lock"))
            except Busy as busy:
                raise ConfigError(f"{self.dir.parent} is being written by another a2pm run "
                                  f"(pid {busy.holder or 'unknown'}); wait for it or choose "
                                  "another --out", field="out") from None
            for stale in self.dir.glob(TMP_PREFIX + "*") if self.dir.is_dir() else ():
                stale.unlink(missing_ok=True)
            yield


def check_settings(out_dir: Path, settings: dict, overwrite: bool) -> None:
    """``OUT_DIR/settings.json`` records what the folder's matches were made with.  A folder
    made with other settings is refused (``--overwrite`` empties it instead)."""
    path = out_dir / "settings.json"
    if path.is_file() and not overwrite:
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            old = None
        if old != settings:
            diff = ("unreadable" if not isinstance(old, dict) else ", ".join(
                f"{k} {old.get(k)!r} (now {settings.get(k)!r})"
                for k in sorted(set(old) | set(settings)) if old.get(k) != settings.get(k)))
            raise ConfigError(f"{out_dir} holds matches made with other settings ({diff}); "
                              "pass --overwrite to replace them, or choose another --out",
                              field="out")
    elif overwrite or not path.is_file():
        stale = [out_dir / n for n in OUTPUTS if (out_dir / n).exists()]
        if stale and not overwrite:
            raise ConfigError(f"{out_dir} holds {stale[0].name} without a settings.json "
                              "(not made by a2pm); pass --overwrite or choose another --out",
                              field="out")
        for p in stale:
            shutil.rmtree(p) if p.is_dir() else p.unlink()
        PairStore(out_dir).clear()
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(settings, indent=1, sort_keys=True) + "\n")
