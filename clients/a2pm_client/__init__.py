"""a2pm-client: the Python SDK of the a2pm matching service (httpx + numpy, no torch).

>>> from a2pm_client import Client
>>> with Client("http://127.0.0.1:8000") as c:
...     r = c.match("a.jpg", "b.jpg", K0=K0, K1=K1)
...     r.points0, r.points1, r.pose.R, r.pose.t
...     c.upload_map("maps/fountain")              # a map folder (packed here) or archive
...     loc = c.localize("query.jpg", map="fountain", K=K)
...     loc.localized, loc.R, loc.t, loc.qvec, loc.inliers
...     c.extend_map("fountain", ["new1.jpg", "new2.jpg"], K=K).map.version

Coordinates are pixels of the images as sent, x right, y down, the centre of the
top-left pixel at (0, 0).
"""

from ._client import DEFAULT_TIMEOUT, AsyncClient, BaseClient, Client
from ._errors import (A2PMClientError, APIError, Conflict, DeadlineExceeded, InvalidArchive,
                      InvalidInput, InvalidOption, NotFound, NotReady, Overloaded, PayloadTooLarge,
                      ServerError, TransportError, Unauthorized, UnsupportedMedia, WorkerDied)
from ._images import png_bytes
from ._maps import InvalidMap, pack_map
from ._types import (Area, ImageRef, LocalizeResult, MapExtension, MapInfo, MatchResult, Pose,
                     ScreenedOut)

__version__ = "0.1.0"

__all__ = ["Client", "AsyncClient", "BaseClient", "DEFAULT_TIMEOUT", "MatchResult", "Pose", "Area", "ScreenedOut",
           "ImageRef", "png_bytes", "MapInfo", "MapExtension", "LocalizeResult", "pack_map", "InvalidMap",
           "InvalidArchive", "Conflict", "A2PMClientError", "TransportError", "APIError", "InvalidInput",
           "InvalidOption", "Unauthorized", "NotFound", "PayloadTooLarge", "UnsupportedMedia",
           "ServerError", "WorkerDied", "Overloaded", "NotReady", "DeadlineExceeded", "__version__"]
