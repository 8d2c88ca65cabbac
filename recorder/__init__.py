"""Capture: input devices, the teleop publisher and the recorder service (over zenoh).

``devices/`` (one module per device, chosen by name), ``teleop.py`` (device -> samples on
zenoh, with a history for recovery), the recorder service: ``service.py`` (writer loop, zenoh
wiring, status) combining ``streams.py`` (samples, gaps and their recovery), ``episodes.py``
(episodes, crash recovery), ``publishing.py`` (path -> repair -> repaired path) and
``control.py`` (control requests); ``episode_file.py`` (the record format), ``finalize.py``
(episode -> path), ``export.py`` (MCAP, .npy), ``demo.py``, ``bench.py``.
docs/recorder.md describes it all. zenoh is imported only where a session is used.
"""
