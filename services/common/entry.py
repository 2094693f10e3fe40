"""A process's entry point, the same for every command: errors in what the user gave exit 2 with
one line naming the problem, Ctrl-C exits 130, a closed output pipe (``wmr status | head``) exits 0.

``wmr NAME ARGS`` and ``python -m services.NAME ARGS`` both end here.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Sequence

from wmr.errors import ConfigError


def run_main(command: str, main: Callable[[list[str]], int], argv: Sequence[str] | None = None) -> int:
    """``main(argv)`` with the exit codes above; ``command`` names it in the error line."""
    try:
        return int(main(list(sys.argv[1:] if argv is None else argv)))
    except ConfigError as exc:
        print(f"wmr {command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        with contextlib.suppress(OSError):
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - nothing more reaches the closed pipe
        return 0
