"""The web dashboard of wmr-dob (viser): scene, live charts, commands and load tests, over zenoh.

``wmr dashboard`` (:func:`dashboard.app.main`) serves it; :mod:`dashboard.state` is the pure
state it renders, :mod:`dashboard.service` its zenoh side, :mod:`dashboard.ui` the page and
:mod:`dashboard.load_test` the load test (the shared live run). See README.md for the layout.
"""

from dashboard.state import DashboardState, LoopStats, Ring

__all__ = ["DashboardState", "LoopStats", "Ring"]
