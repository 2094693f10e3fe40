"""``python -m services.controller``: the tracking-controller service (same as ``wmr controller``)."""

from __future__ import annotations

import sys

from services.controller.service import main
from wmr.errors import ConfigError

if __name__ == "__main__":
    try:
        code = main()
    except ConfigError as exc:
        print(f"wmr controller: error: {exc}", file=sys.stderr)
        code = 2
    except KeyboardInterrupt:
        code = 130
    raise SystemExit(code)
