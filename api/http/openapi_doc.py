"""openapi/openapi.json: the API's description dumped from the app (``make openapi`` rewrites it;
a test fails when the committed file drifts from the code)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

OPENAPI_PATH = Path(__file__).resolve().parents[2] / "openapi" / "openapi.json"


def openapi_text() -> str:
    from api.core.settings import Settings
    from api.http.app import create_app

    app = create_app(Settings(data_dir=Path("/nonexistent-openapi-dump")))
    return json.dumps(app.openapi(), indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def main() -> int:
    OPENAPI_PATH.parent.mkdir(parents=True, exist_ok=True)
    OPENAPI_PATH.write_text(openapi_text(), encoding="utf-8")
    sys.stdout.write(f"wrote {OPENAPI_PATH}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
