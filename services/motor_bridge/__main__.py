"""``python -m services.motor_bridge``: the same as ``wmr motor_bridge``."""

from services.motor_bridge.service import main

raise SystemExit(main())
