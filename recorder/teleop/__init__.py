"""The device side of capture: a device's samples on zenoh, with a history for recovery.

``publisher.py`` (:class:`DeviceChannel`: one device's publisher, liveliness token, info and
history queryables; :func:`run_loop`, :func:`teleop`) and ``tick_encoding.py`` (a sample
encoded in place each tick). The devices themselves are in ``recorder.devices``.
"""

from .publisher import (HISTORY_BATCH, HISTORY_QUERIES_PER_S, MAX_HISTORY_QUERY, DeviceChannel,  # noqa: F401
                        RecorderWatch, TokenBucket, run_loop, teleop)
