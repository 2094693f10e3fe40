"""The ``wmr`` command line, the top of the house: it may import the core (``wmr``), the services
and the dashboard; nothing imports it back. ``cli.main`` parses and dispatches; the service
commands (``wmr simulator``, ``wmr up`` ...) run their module's ``main(argv)``."""
