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
from ._types import ImageRef, MatchResult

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

    def _request(self, method: str, path: str, **kwargs) -> dict:
        attempt = 0
        while True:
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

    async def _request(self, method: str, path: str, **kwargs) -> dict:
        attempt = 0
        while True:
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


def _progress(total: int, enabled: bool) -> Any:
    if not enabled:
        return _NoBar()
    try:
        from tqdm.auto import tqdm
    except ImportError:  # tqdm is optional: no bar then
        return _NoBar()
    return tqdm(total=total, unit="pair", desc="a2pm match")


def _finish(results: list, return_exceptions: bool) -> list:
    if not return_exceptions:
        for r in results:
            if isinstance(r, BaseException):
                raise r
    return results
