"""The a2pm matching service: a FastAPI app over a pool of pipeline workers.

``create_app(settings)`` builds the app; ``a2pm serve`` runs it under uvicorn.
See README.md ("The service") for the API, and :mod:`service.schemas` for the
request options and answers.
"""

from .settings import Settings

__all__ = ["Settings", "create_app"]


def create_app(*args, **kwargs):
    """See :func:`service.app.create_app` (imported lazily: FastAPI is not needed to read settings)."""
    from .app import create_app as _create
    return _create(*args, **kwargs)
