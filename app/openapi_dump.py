"""Write the API's OpenAPI schema as JSON (the dashboard's typed client is generated from it).

Usage: ``python -m app.openapi_dump OUT.json``. Builds the app without starting it (no rig, no database).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    from app.main import create_app

    if len(argv) != 1:
        sys.stderr.write("usage: python -m app.openapi_dump OUT.json\n")
        return 2
    schema = create_app(live_view=False).openapi()
    Path(argv[0]).write_text(json.dumps(schema, indent=1, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
