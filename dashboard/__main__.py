"""``python -m dashboard``: the same as ``wmr dashboard``."""

import sys

from dashboard.app import main
from wmr.errors import ConfigError

try:
    raise SystemExit(main(sys.argv[1:]))
except ConfigError as exc:
    print(f"wmr dashboard: error: {exc}", file=sys.stderr)
    raise SystemExit(2) from None
except KeyboardInterrupt:
    raise SystemExit(130) from None
