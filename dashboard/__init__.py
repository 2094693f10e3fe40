"""The web dashboard of wmr-dob (viser): scene, live charts, commands and load tests, over zenoh.

``wmr dashboard`` (:func:`dashboard.app.main`) serves it; :mod:`dashboard.state` is the pure
state it renders.
"""

from dashboard.state import DashboardState, LoopStats, Ring

__all__ = ["DashboardState", "LoopStats", "Ring"]
