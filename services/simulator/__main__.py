"""``python -m services.simulator``: the same as ``wmr simulator``."""

from services.common.entry import run_main
from services.simulator.service import main

raise SystemExit(run_main("simulator", main))
