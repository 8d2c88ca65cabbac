"""Networked commands (serve repair, request, router). Filled in by the service issue."""


def register(sub, serve_sub) -> None:
    """Add this package's commands to the ``pathmod`` CLI; zenoh is imported only when one runs."""
