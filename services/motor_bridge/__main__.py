"""``python -m services.motor_bridge``: the same as ``wmr motor-bridge``."""

from services.common.entry import run_main
from services.motor_bridge.service import main

raise SystemExit(run_main("motor_bridge", main))
