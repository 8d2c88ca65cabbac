"""The recorder service: every device's samples -> durable episode files -> paths for repair.

``recorder.py`` (:class:`Recorder`: the writer loop, the zenoh wiring, status) wires the parts,
each handed what it may touch: ``table.py`` (the streams, bound to their device sessions),
``streams.py`` (the intake of samples, info, liveliness), ``recovery.py`` (gaps fetched from
the devices' histories), ``episodes.py`` (episodes, crash recovery), ``publishing.py`` (path ->
repair -> repaired path), ``control.py`` (control requests) and ``live.py`` (each episode
repaired while it records, in a worker process). ``settings.py`` (RecorderSettings),
``tally.py`` (counters, errors, the guard), ``store.py`` (the store's health), ``fair.py``,
``gaps.py`` and ``latency.py`` are what they share.

(Importing the package imports none of them: ``python -m recorder.service.live``, the live
worker, must not load the service first, and the command line reads RecorderSettings alone.)
"""

_EXPORTS = {"Recorder": "recorder", "DRAIN_BATCH": "recorder", "IDLE_SLEEP": "recorder", "SAMPLE_QUEUE": "recorder",
            "RecorderSettings": "settings"}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    """``from recorder.service import Recorder, RecorderSettings`` (and the writer's constants)."""
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
