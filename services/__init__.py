"""Service processes: thin asyncio wrappers around the ``wmr`` core that talk over Zenoh."""
