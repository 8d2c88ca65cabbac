"""The network's shared vocabulary: what every networked part of pathmod (devices, the recorder,
repair services, clients) says and checks alike, and nothing that runs a service.

  keys.py            every key expression under a prefix, the one id rule (check_id), digest
  errors.py          the one error type (ProtocolError) and its code table (ERROR_CODES)
  protocol.py        the repair messages (path, repair_request, repair_reply, error, status)
  capture.py         the capture messages (sample, feedback, device info, history; paths put for repair)
  control.py         the recorder's control ops and their decoder
  zenoh_config.py    the zenoh flags and config helpers every networked command shares
  link_watch.py      a session's lost and regained links
  scene_registry.py  the scenes a service knows, by name only
  procs.py           process helpers (free ports, a child's environment, polling, stopping)

services/ (the repair service) and recorder/ import from here and never from each other
(tests/test_layers.py).
"""
