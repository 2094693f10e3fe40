"""wmr: the transport-free core of wmr-dob (model, controllers, trajectories, experiments).

Nothing in this package talks to a network or a device; the services under ``services/``
wrap it.
"""

__version__ = "0.1.0"
