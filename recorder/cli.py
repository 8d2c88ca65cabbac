"""Capture commands (teleop, serve recorder, demo). Filled in by the recorder issue."""


def register(sub, serve_sub) -> None:
    """Add this package's commands to the ``pathmod`` CLI; zenoh is imported only when one runs."""
