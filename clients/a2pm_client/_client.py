"""``Client`` and ``AsyncClient``: the a2pm service over HTTP.

Both are context managers around one ``httpx`` client (connection pooling), with
a default timeout and retries with exponential backoff on 429 / 503 (honouring
``Retry-After``) and on connection errors.  ``match`` takes each image as a path,
bytes (an encoded file), a numpy array or an :class:`ImageRef` from ``upload``.
"""

from __future__ import annotations

import asyncio
import json
import random
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Iterable, Sequence

import httpx
import numpy as np

from ._errors import TransportError, error_from_response
from ._images import to_bytes
from ._maps import pack_map
from ._types import ImageRef, LocalizeResult, MapExtension, MapInfo, MatchResult

__all__ = ["BaseClient", "Client", "AsyncClient", "DEFAULT_TIMEOUT"]

# choice: a DMESA pair takes a few seconds on a CPU core, more behind a queue
DEFAULT_TIMEOUT = httpx.Timeout(120.0, connect=10.0)
RETRY_STATUSES = (429, 503)


def _matrix(K):
    return None if K is None else np.asarray(K, dtype=np.float64).tolist()


class BaseClient:
    """What the two clients share: the request building, the retry policy."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", *, api_key: str | None = None,
                 timeout: float | httpx.Timeout = DEFAULT_TIMEOUT, retries: int = 3,
                 backoff_s: float = 0.5, max_backoff_s: float = 8.0):
        self.base_url = base_url.rstrip("/")
        self.headers = {"X-API-Key": api_key} if api_key else {}
        self.timeout = timeout if isinstance(timeout, httpx.Timeout) else httpx.Timeout(timeout)
        self.retries, self.backoff_s, self.max_backoff_s = retries, backoff_s, max_backoff_s

    @staticmethod
    def options(area=None, matcher=None, size=None, K0=None, K1=None, max_matches=None,
                **extra) -> dict:
        """The ``options`` JSON object (None values left out: the service's defaults apply)."""
        opts = {"area": area, "matcher": matcher, "size": size, "K0": _matrix(K0), "K1": _matrix(K1),
                "max_matches": max_matches, **extra}
        return {k: v for k, v in opts.items() if v is not None}

    @staticmethod
    def _form(img0, img1, options: dict):
        files, data = {}, {}
        for side, img in (("image0", img0), ("image1", img1)):
            if isinstance(img, ImageRef):
                data[f"{side}_id"] = img.id
            else:
                name, blob = to_bytes(img)
                files[side] = (name, blob, "application/octet-stream")
        if options:
            data["options"] = json.dumps(options)
        return files, data

    @staticmethod
    def _localize_form(image, map: str, K, options: dict):
        """The form of ``POST /v1/localize`` (None options left out: the map's defaults)."""
        opts = {k: v for k, v in {**options, "K": _matrix(K)}.items() if v is not None}
        data = {"map": map}
        files = {}
        if isinstance(image, ImageRef):
            data["image_id"] = image.id
        else:
            name, blob = to_bytes(image)
            files["image"] = (name, blob, "application/octet-stream")
        if opts:
            data["options"] = json.dumps(opts)
        return files, data

    @staticmethod
    def _extend_form(images, K, options: dict):
        """The form of ``POST /v1/maps/{id}/images``: ``images`` a list (paths, bytes, arrays)
        or a dict name -> image; ``K`` one 3x3 for all, or a dict name -> 3x3."""
        items = list(images.items()) if isinstance(images, dict) else \
            [(None, im) for im in images]
        if not items:
            raise ValueError("extend_map needs one image at least")
        files, names = [], []
        for i, (name, image) in enumerate(items):
            default, blob = to_bytes(image)
            name = name or (default if default not in ("image", "image.png") else
                            f"image-{i}{'.png' if default.endswith('.png') else ''}")
            files.append(("images", (name, blob, "application/octet-stream")))
            names.append(name)
        Ks = {}
        if isinstance(K, dict):
            Ks = {n: _matrix(k) for n, k in K.items()}
        elif K is not None:
            Ks = {n: _matrix(K) for n in names}
        opts = {k: v for k, v in {**options, "K": Ks or None}.items() if v is not None}
        return files, ({"options": json.dumps(opts)} if opts else {})

    @staticmethod
    def _archive(path):
        """(archive path, whether it is a temporary one): a map folder is packed here."""
        import pathlib
        path = pathlib.Path(path)
        if path.is_dir():
            return pack_map(path), True
        if not path.is_file():
            raise FileNotFoundError(f"no map archive or map folder at {path}")
        return path, False

    @staticmethod
    def _map_form(f, name: str, id: str | None, replace: bool):
        data = {"replace": "true" if replace else "false"}
        if id is not None:
            data["id"] = id
        return {"archive": (name, f, "application/gzip")}, data

    @staticmethod
    def _default_id(path, packed: bool) -> str | None:
        """A folder's name is its map's id unless one is given (the archive's folder is
        the service's default for an archive)."""
        import pathlib
        return pathlib.Path(path).resolve().name if packed else None

    def _delay(self, attempt: int, response: httpx.Response | None) -> float:
        if response is not None and response.headers.get("Retry-After"):
            try:
                return min(float(response.headers["Retry-After"]), self.max_backoff_s)
            except ValueError:
                pass
        return min(self.backoff_s * 2 ** attempt, self.max_backoff_s) * (0.5 + random.random() / 2)

    def _retryable(self, attempt: int, response: httpx.Response | None) -> bool:
        return attempt < self.retries and (response is None or response.status_code in RETRY_STATUSES)

    @staticmethod
    def _checked(response: httpx.Response) -> dict:
        if response.status_code >= 400:
            raise error_from_response(response)
        return response.json()


class Client(BaseClient):
    """Synchronous client: ``with Client(url) as c: r = c.match("a.jpg", "b.jpg", K0=K0, K1=K1)``."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", **kwargs):
        transport = kwargs.pop("transport", None)
        super().__init__(base_url, **kwargs)
        self._http = httpx.Client(base_url=self.base_url, headers=self.headers,
                                  timeout=self.timeout, transport=transport)

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _request(self, method: str, path: str, rewind=(), **kwargs) -> dict:
        attempt = 0
        while True:
            for f in rewind:  # a file sent again on a retry is sent from its start
                f.seek(0)
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.TransportError as exc:
                if not self._retryable(attempt, None):
                    raise TransportError(f"{method} {self.base_url}{path}: {exc}") from exc
                response = None
            if response is not None and not self._retryable(attempt, response):
                return self._checked(response)
            time.sleep(self._delay(attempt, response))
            attempt += 1

    def match(self, image0, image1, *, area=None, matcher=None, size=None, K0=None, K1=None,
              max_matches=None, **options) -> MatchResult:
        """Match one pair; see :meth:`BaseClient.options` for the settings."""
        files, data = self._form(image0, image1, self.options(area, matcher, size, K0, K1,
                                                              max_matches, **options))
        return MatchResult.from_json(self._request("POST", "/v1/match", files=files, data=data))

    def upload(self, image, area: str | None = None) -> ImageRef:
        """Upload one image (its per-image products are computed now); match it by the result."""
        name, blob = to_bytes(image)
        return ImageRef.from_json(self._request("POST", "/v1/images", files={
            "image": (name, blob, "application/octet-stream")}, data={"area": area} if area else {}))

    def info(self) -> dict:
        return self._request("GET", "/v1/info")

    # -- localization
    def upload_map(self, path, id: str | None = None, replace: bool = True) -> MapInfo:
        """Upload a map: a packed archive (``a2pm map pack``) or a map folder, checked against
        its manifest and packed here on the fly (into a temporary file, removed after).
        ``id``: the map's id (default: the folder's name; for an archive, its folder's);
        ``replace``: replace a map with this id (else the service answers 409)."""
        archive, packed = self._archive(path)
        id = id if id is not None else self._default_id(path, packed)
        try:
            with open(archive, "rb") as f:
                files, data = self._map_form(f, archive.name, id, replace)
                return MapInfo.from_json(self._request("POST", "/v1/maps", rewind=(f,),
                                                       files=files, data=data))
        finally:
            if packed:
                archive.unlink(missing_ok=True)

    def maps(self) -> list[MapInfo]:
        """The service's maps."""
        return [MapInfo.from_json(m) for m in self._request("GET", "/v1/maps")["maps"]]

    def get_map(self, id: str) -> MapInfo:
        return MapInfo.from_json(self._request("GET", f"/v1/maps/{id}"))

    def extend_map(self, id: str, images, K=None, **options) -> MapExtension:
        """Add ``images`` (a list of paths, bytes or arrays, or a dict name -> image) to map
        ``id``: each localized, registered and refined into a new version of the map.  ``K``:
        one 3x3 for all, or a dict name -> 3x3 (else EXIF, else estimated); ``options``: k,
        min_inliers, max_error_px (ExtendOptions).  Images not added are in ``refused`` with
        why; Conflict (409) while another extension of the map runs."""
        files, data = self._extend_form(images, K, options)
        return MapExtension.from_json(self._request("POST", f"/v1/maps/{id}/images",
                                                    files=files, data=data))

    def rollback_map(self, id: str) -> MapInfo:
        """Serve the map's version before the current one again (A2PMError 409: none kept)."""
        return MapInfo.from_json(self._request("POST", f"/v1/maps/{id}/rollback"))

    def delete_map(self, id: str) -> MapInfo:
        """Delete map ``id`` (NotFound when there is none); returns what it was."""
        return MapInfo.from_json(self._request("DELETE", f"/v1/maps/{id}"))

    def localize(self, image, map: str, *, K=None, k: int | None = None,
                 **options) -> LocalizeResult:
        """Localize ``image`` (a path, bytes, an array or an :class:`ImageRef`) in the map
        ``map``; ``K``: its 3x3 intrinsics (else EXIF's, else estimated); ``k``: database
        images retrieved; ``options``: area, matcher, size, max_matches, max_keypoints,
        min_inliers, max_error_px, covisibility, rotations, timeout_s (LocalizeOptions)."""
        files, data = self._localize_form(image, map, K, {"k": k, **options})
        return LocalizeResult.from_json(self._request("POST", "/v1/localize", files=files,
                                                      data=data))

    def ready(self) -> bool:
        try:
            return self._http.get("/readyz").status_code == 200
        except httpx.TransportError:
            return False

    def match_many(self, pairs: Iterable[Sequence], concurrency: int = 4, progress: bool = True,
                   return_exceptions: bool = False, **options) -> list:
        """Match many pairs, ``concurrency`` at a time; results in the order of ``pairs``.

        Each pair is ``(image0, image1)`` or ``(image0, image1, {per-pair options})``.
        With ``return_exceptions`` a failed pair gives its exception in the list;
        otherwise the first failure is raised once the others are done.
        """
        pairs = list(pairs)
        bar = _progress(len(pairs), progress)

        def one(pair):
            try:
                extra = pair[2] if len(pair) > 2 else {}
                return self.match(pair[0], pair[1], **{**options, **extra})
            except Exception as exc:  # noqa: BLE001 - collected, see return_exceptions
                return exc
            finally:
                bar.update(1)
        try:
            with ThreadPoolExecutor(max_workers=max(1, concurrency)) as ex:
                results = list(ex.map(one, pairs))
        finally:
            bar.close()
        return _finish(results, return_exceptions)


    def match_pairs(self, images_dir, pairs: Iterable[Sequence[str]], *, intrinsics=None,
                    on_result=None, concurrency: int = 4, progress: bool = True,
                    area: str | None = None, **options) -> list:
        """Match a pair list of one images folder, each image uploaded once.

        ``pairs``: ``(name0, name1)`` names relative to ``images_dir`` (a pairs file's
        lines, see ``a2pm.sfm.pairs``); ``intrinsics``: ``{name: K}`` (3x3) or None (the
        service then answers F).  Each image is uploaded once (``upload``: the service
        prepares its per-image products) and every pair is matched by reference,
        ``concurrency`` at a time.  ``on_result(name0, name1, result)`` is called (from a
        worker thread) as each pair finishes, so a caller can store it at once (this is
        what ``a2pm match-pairs --server`` and its COLMAP / hloc exporters do); without
        it the results are returned as ``[(name0, name1, MatchResult), ...]`` in order.
        The first failure is raised once the pairs in flight are done.
        """
        import pathlib
        from concurrent.futures import FIRST_EXCEPTION, wait

        root = pathlib.Path(images_dir)
        pairs = [tuple(p) for p in pairs]
        names = sorted({n for p in pairs for n in p})
        refs: dict = {}
        bar = _progress(len(pairs), progress, "a2pm match-pairs")
        results: list = [None] * len(pairs)

        def one(i: int, a: str, b: str):
            K = intrinsics or {}
            r = self.match(refs[a], refs[b], area=area, K0=K.get(a), K1=K.get(b), **options)
            if on_result is not None:
                on_result(a, b, r)
            else:
                results[i] = (a, b, r)
            bar.update(1)
        try:
            with ThreadPoolExecutor(max_workers=max(1, concurrency)) as ex:
                uploads = {n: ex.submit(self.upload, root / n, area) for n in names}
                for n, fut in uploads.items():
                    refs[n] = fut.result()
                futures = [ex.submit(one, i, a, b) for i, (a, b) in enumerate(pairs)]
                done, pending = wait(futures, return_when=FIRST_EXCEPTION)
                for fut in pending:
                    fut.cancel()
                for fut in futures:
                    if fut.done() and not fut.cancelled() and fut.exception() is not None:
                        raise fut.exception()
        finally:
            bar.close()
        return [] if on_result is not None else results


class AsyncClient(BaseClient):
    """Asynchronous twin: ``async with AsyncClient(url) as c: r = await c.match(a, b)``."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", **kwargs):
        transport = kwargs.pop("transport", None)
        super().__init__(base_url, **kwargs)
        self._http = httpx.AsyncClient(base_url=self.base_url, headers=self.headers,
                                       timeout=self.timeout, transport=transport)

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _request(self, method: str, path: str, rewind=(), **kwargs) -> dict:
        attempt = 0
        while True:
            for f in rewind:
                f.seek(0)
            try:
                response = await self._http.request(method, path, **kwargs)
            except httpx.TransportError as exc:
                if not self._retryable(attempt, None):
                    raise TransportError(f"{method} {self.base_url}{path}: {exc}") from exc
                response = None
            if response is not None and not self._retryable(attempt, response):
                return self._checked(response)
            await asyncio.sleep(self._delay(attempt, response))
            attempt += 1

    async def match(self, image0, image1, *, area=None, matcher=None, size=None, K0=None, K1=None,
                    max_matches=None, **options) -> MatchResult:
        files, data = self._form(image0, image1, self.options(area, matcher, size, K0, K1,
                                                              max_matches, **options))
        return MatchResult.from_json(await self._request("POST", "/v1/match", files=files, data=data))

    async def upload(self, image, area: str | None = None) -> ImageRef:
        name, blob = to_bytes(image)
        return ImageRef.from_json(await self._request("POST", "/v1/images", files={
            "image": (name, blob, "application/octet-stream")}, data={"area": area} if area else {}))

    async def info(self) -> dict:
        return await self._request("GET", "/v1/info")

    # -- localization (as on Client)
    async def upload_map(self, path, id: str | None = None, replace: bool = True) -> MapInfo:
        archive, packed = await asyncio.to_thread(self._archive, path)  # packing reads files
        id = id if id is not None else self._default_id(path, packed)
        try:
            with open(archive, "rb") as f:
                files, data = self._map_form(f, archive.name, id, replace)
                return MapInfo.from_json(await self._request("POST", "/v1/maps", rewind=(f,),
                                                             files=files, data=data))
        finally:
            if packed:
                archive.unlink(missing_ok=True)

    async def maps(self) -> list[MapInfo]:
        return [MapInfo.from_json(m) for m in (await self._request("GET", "/v1/maps"))["maps"]]

    async def get_map(self, id: str) -> MapInfo:
        return MapInfo.from_json(await self._request("GET", f"/v1/maps/{id}"))

    async def extend_map(self, id: str, images, K=None, **options) -> MapExtension:
        files, data = self._extend_form(images, K, options)
        return MapExtension.from_json(await self._request("POST", f"/v1/maps/{id}/images",
                                                          files=files, data=data))

    async def rollback_map(self, id: str) -> MapInfo:
        return MapInfo.from_json(await self._request("POST", f"/v1/maps/{id}/rollback"))

    async def delete_map(self, id: str) -> MapInfo:
        return MapInfo.from_json(await self._request("DELETE", f"/v1/maps/{id}"))

    async def localize(self, image, map: str, *, K=None, k: int | None = None,
                       **options) -> LocalizeResult:
        files, data = self._localize_form(image, map, K, {"k": k, **options})
        return LocalizeResult.from_json(await self._request("POST", "/v1/localize",
                                                            files=files, data=data))

    async def ready(self) -> bool:
        try:
            return (await self._http.get("/readyz")).status_code == 200
        except httpx.TransportError:
            return False

    async def match_many(self, pairs: Iterable[Sequence], concurrency: int = 4,
                         progress: bool = True, return_exceptions: bool = False,
                         **options) -> list:
        """As :meth:`Client.match_many`, with at most ``concurrency`` requests in flight."""
        pairs = list(pairs)
        bar = _progress(len(pairs), progress)
        gate = asyncio.Semaphore(max(1, concurrency))

        async def one(pair):
            async with gate:
                try:
                    extra = pair[2] if len(pair) > 2 else {}
                    return await self.match(pair[0], pair[1], **{**options, **extra})
                except Exception as exc:  # noqa: BLE001
                    return exc
                finally:
                    bar.update(1)
        try:
            results = await asyncio.gather(*(one(p) for p in pairs))
        finally:
            bar.close()
        return _finish(list(results), return_exceptions)


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, enabled: bool, desc: str = "a2pm match") -> Any:
    if not enabled:
        return _NoBar()
    try:
        from tqdm.auto import tqdm
    except ImportError:  # tqdm is optional: no bar then
        return _NoBar()
    return tqdm(total=total, unit="pair", desc=desc)  # with pairs/s and the ETA


def _finish(results: list, return_exceptions: bool) -> list:
    if not return_exceptions:
        for r in results:
            if isinstance(r, BaseException):
                raise r
    return results
