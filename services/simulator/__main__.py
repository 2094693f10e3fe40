"""``python -m services.simulator``: the same as ``wmr simulator``."""

from services.simulator.service import main

raise SystemExit(main())
