"""``python -m services.vision [vision|camera-sim|calibrate|markers] ...`` (default: vision).

The same as ``wmr vision``, ``wmr camera-sim``, ``wmr calibrate`` and ``wmr markers``.
"""

from __future__ import annotations

import importlib
import sys

from services.common.entry import run_main

COMMANDS = {
    "vision": "services.vision.service",
    "camera-sim": "services.vision.camera_sim",
    "calibrate": "services.vision.calibrate",
    "markers": "services.vision.markers",
}


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    name = args.pop(0) if args and args[0] in COMMANDS else "vision"
    return run_main(name, importlib.import_module(COMMANDS[name]).main, args)


if __name__ == "__main__":
    raise SystemExit(main())
