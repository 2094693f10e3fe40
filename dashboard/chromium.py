"""The headless Chromium that the dashboard's browser test and benchmark drive (via Playwright).

Debian's ``/usr/bin/chromium`` rather than a browser Playwright downloads, with the flags that
make it run in a container without a GPU or network: no sandbox (root in a container), no GPU
process acceleration (WebGL falls back to software), and none of the background services
that would try to reach the internet. Kept here, in one place, so that the test and the
benchmark measure the same browser.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS: tuple[str, ...] = (
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)


def have_chromium() -> bool:
    return CHROMIUM.exists()


def launch_chromium(playwright: Any, **kwargs: Any) -> Any:
    """A headless ``Browser`` from a started Playwright (``sync_playwright().start()`` or the
    object its context manager yields); ``kwargs`` go to ``chromium.launch``."""
    return playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=list(CHROMIUM_ARGS), **kwargs)


__all__ = ["CHROMIUM", "CHROMIUM_ARGS", "have_chromium", "launch_chromium"]
