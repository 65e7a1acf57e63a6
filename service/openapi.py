"""The OpenAPI document of the app, as checked in at the repository root (``openapi.json``).

``python -m service.openapi`` rewrites it; ``python -m service.openapi --check`` exits
1 when the checked-in file is stale.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

__all__ = ["openapi_text", "OPENAPI_PATH"]

OPENAPI_PATH = Path(__file__).resolve().parents[1] / "openapi.json"


def openapi_text() -> str:
    from .app import create_app
    from .settings import Settings
    # fixed settings: the document must not depend on the environment it is generated in
    app = create_app(Settings(_env_file=None, workers=1), start_pool=False)
    return json.dumps(app.openapi(), indent=1, sort_keys=True) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    text = openapi_text()
    if "--check" in argv:
        if not OPENAPI_PATH.is_file() or OPENAPI_PATH.read_text() != text:
            print(f"{OPENAPI_PATH} is stale: run python -m service.openapi", file=sys.stderr)
            return 1
        return 0
    OPENAPI_PATH.write_text(text)
    print(f"wrote {OPENAPI_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
