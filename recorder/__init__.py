"""Capture: input devices, the teleop publisher and the recorder service (over zenoh).

``devices/`` (one module per device, chosen by name; the scripted operator's routes),
``teleop/`` (device -> samples on zenoh, with a history for recovery), ``service/`` (the
recorder service: samples -> episode files -> paths for repair, in explicit parts);
``episode_file.py`` (the record format), ``finalize.py`` (episode -> path), ``timed.py``
(episode -> timed repair), ``export*.py`` (MCAP, ROS 2, LeRobot, .npy), ``client.py`` (the
control client), ``demo.py``, ``cli.py``. docs/recorder.md describes it all. zenoh is imported
only where a session is used.
"""
