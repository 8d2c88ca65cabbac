"""Latency histograms of the recorder: fixed 0.1 ms bins, so recording a sample's latency is one
integer division and one increment (no allocation on the hot path)."""

from __future__ import annotations

import numpy as np

LAT_BIN_US = 100  # latency histogram: 0.1 ms bins up to 10 s
LAT_BIN_NS = LAT_BIN_US * 1000
LAT_BINS = 100_000


def hist_percentile_ms(hist: np.ndarray, pct: float) -> float | None:
    """The ``pct``-th percentile (upper bin edge, ms) of a latency histogram of LAT_BIN_US bins."""
    total = int(hist.sum())
    if not total:
        return None
    k = int(np.searchsorted(np.cumsum(hist), pct / 100.0 * total))
    return (k + 1) * LAT_BIN_US / 1000.0
