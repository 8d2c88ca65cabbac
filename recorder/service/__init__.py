"""The recorder service: every device's samples -> durable episode files -> paths for repair.

``recorder.py`` (:class:`Recorder`: the writer loop, the zenoh wiring, status) combines the
parts, one module each: ``streams.py`` (samples, gaps and their recovery), ``episodes.py``
(episodes, crash recovery), ``publishing.py`` (path -> repair -> repaired path), ``control.py``
(control requests) and ``live.py`` (each episode repaired while it records, in a worker
process); ``fair.py``, ``gaps.py``, ``store.py`` and ``latency.py`` are what they use.
"""

from .recorder import DRAIN_BATCH, IDLE_SLEEP, SAMPLE_QUEUE, Recorder, RecorderSettings  # noqa: F401
