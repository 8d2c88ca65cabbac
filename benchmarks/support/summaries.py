"""Reading a recorder store's episode summaries while the recorder writes them (the benchmarks
poll these until the episode they wait for is done)."""

from __future__ import annotations

import json
import os
from typing import Callable


def episode_summary(store: str, device: str, done: Callable[[dict], bool]) -> dict | None:
    """The ``summary.json`` of the first of ``device``'s episodes in ``store`` for which
    ``done(summary)`` holds, with ``dir`` (its folder) added; None while there is none. One that
    cannot be read yet (being replaced) is passed over: the caller polls again."""
    for eid in sorted(os.listdir(store)):
        if not eid.startswith(device + "-"):
            continue
        try:
            with open(os.path.join(store, eid, "summary.json")) as f:
                s = json.load(f)
        except (OSError, ValueError):
            continue
        if done(s):
            return {**s, "dir": os.path.join(store, eid)}
    return None
