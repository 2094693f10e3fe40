"""``python -m cli ARGS`` is ``wmr ARGS`` (for a checkout whose venv is not on PATH)."""

from cli.main import main

raise SystemExit(main())
