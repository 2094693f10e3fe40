"""The library under every service process: zenoh node and client, settings, liveliness, live runs, recording."""
