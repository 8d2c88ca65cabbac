"""Comparison benchmarks (``python -m benchmarks.compare``); OMPL is the optional ``bench`` extra."""
