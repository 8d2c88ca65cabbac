"""A minimal in-process repair responder: ``<prefix>/paths/<id>`` -> ``pathmod.repair.repair`` ->
``<prefix>/repaired/<id>``.

A stand-in for the repair service (``pathmod serve repair``, services/) so the recorder's tests
and the demo run without it; the demo uses the real service when it is installed. Each path is
repaired on one worker thread (zenoh callbacks must not block), toward the path's own ends
(``query="path"``: a recorded path starts and ends where the operator did).
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import msgpack

from pathmod.codec import encode_array

from . import keys, messages


class RepairResponder:
    def __init__(self, session, prefix: str = keys.DEFAULT_PREFIX, methods=None, seed: int = 0):
        self.session, self.prefix, self.methods, self.seed = session, prefix, methods, seed
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="repair")
        self.repaired, self.failed = 0, 0
        self.errors: list[str] = []
        self._lock = threading.Lock()
        self._sub = None

    def start(self) -> "RepairResponder":
        self._sub = self.session.declare_subscriber(
            keys.paths(self.prefix), lambda s: self._pool.submit(self._handle, str(s.key_expr), s.payload.to_bytes()))
        return self

    def _handle(self, key: str, payload: bytes) -> None:
        import zenoh
        from pathmod.path import Path
        from pathmod.repair import make_settings, repair
        from pathmod.scenes import load_scene
        from pathmod.space import space_from_description
        try:
            m = messages.decode_path_message(payload)
            scene = load_scene(m["scene"])
            path = Path(m["states"], space_from_description(m["space"]))
            report = repair(scene, path, make_settings(self.methods, seed=self.seed), query="path")
            out = msgpack.packb({"v": 1, "type": "repaired", "path_id": m["path_id"], "scene": m["scene"],
                                 "space": m["space"], "states": encode_array(report.path.states),
                                 "accepted": bool(report.accepted), "metadata": {"repaired_by": "recorder.repair_responder",
                                 "before": report.before.as_dict(), "after": report.after.as_dict() if report.after else None}},
                                use_bin_type=True)
            self.session.put(keys.repaired(self.prefix, m["path_id"]), out, congestion_control=zenoh.CongestionControl.BLOCK)
            with self._lock:
                self.repaired += 1
        except Exception as e:
            with self._lock:
                self.failed += 1
                self.errors.append(f"{key}: {type(e).__name__}: {e}")

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        self._pool.shutdown(wait=True)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()
