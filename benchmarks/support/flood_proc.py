"""Another identity's flood, in a process of its own (``pathmod bench faults``, issue 23).

An attacker is another process, usually another machine: run in the benchmark's own process,
the flood's sending took the GIL and the cores from the recorder and the operator's device
beside it, which measured the bench, not the recorder. ``python -m benchmarks.support.flood_proc
ENDPOINT KIND JSON`` opens its own zenoh client session of ENDPOINT, prints ``ready``, waits for
``go`` on stdin, floods, prints ``sent``, waits for ``end`` (or stdin's end) and prints what it
saw as one JSON line. KIND (arguments in JSON):

- ``start`` (``n``, ``prefix``): ``n`` devices' first samples, each a start event under a fresh
  attachment (a new device session), so ``n`` started episodes stay open;
- ``backlog`` (``n``, ``device``): one session's device sends ``n`` start/stop episodes;
- ``history`` (``queries``, ``device``, ``spread``): ``queries`` history queries for everything
  ``device`` holds, spread over ``spread`` s; the result counts the replies, bytes and ``busy``
  replies, and the queries answered at all and with samples (by ``end``; `pathmod router`
  drops history queries beyond 50 a second per link, which then get no reply).

:class:`Flood` is the parent's side.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time


def _start(session, n: int, prefix: str) -> dict:
    import zenoh
    from pathmod.scenes import load_scene
    from services.net import capture as messages
    from services.net.keys import Keys
    sc = load_scene("walls")
    for i in range(n):
        d = f"{prefix}-{i}"
        info = messages.device_info(d, "walls", sc.space.describe(), 1000.0, "x", "x", run=1)
        # blocking: none is dropped before the recorder sees it
        session.put(Keys().teleop(d, "state"), messages.encode_sample(d, 0, 0, 0, sc.start, 0,
                    [{"event": "start", "info": info}], 1), attachment=os.urandom(16),
                    congestion_control=zenoh.CongestionControl.BLOCK)
    return {"sent": n}


def _backlog(session, n: int, device: str) -> dict:
    import zenoh
    from pathmod.scenes import load_scene
    from services.net import capture as messages
    from services.net.keys import Keys
    sc = load_scene("walls")
    info = messages.device_info(device, "walls", sc.space.describe(), 1000.0, "x", "x", run=1)
    token = os.urandom(16)
    for i in range(n):
        for k, ev in enumerate(({"event": "start", "info": info}, {"event": "stop"})):
            session.put(Keys().teleop(device, "state"), messages.encode_sample(device, 2 * i + k, 0, 0, sc.start, 0,
                        [ev], 1), attachment=token, congestion_control=zenoh.CongestionControl.BLOCK)
    return {"sent": n}


def _history(session, queries: int, device: str, spread: float, got: dict) -> dict:
    import zenoh
    from services.net.keys import Keys
    lock = threading.Lock()
    data, answered = set(), set()  # queries answered with samples / at all (a `pathmod router` drops some)

    def on_reply(i):
        def on(r):
            with lock:
                if r.ok is None:
                    return
                b = r.ok.payload.to_bytes()
                busy = b"busy" in b[:200]
                got["replies"] += 1
                got["bytes"] += len(b)
                got["busy"] += busy
                answered.add(i)
                if not busy:
                    data.add(i)
                got["with_data"], got["answered"] = len(data), len(answered)
        return on
    key = Keys().teleop(device, "history")
    t0 = time.monotonic()
    for i in range(queries):
        time.sleep(max(0.0, t0 + spread * i / queries - time.monotonic()))
        session.get(f"{key}?from=0;to={2 ** 62}", zenoh.handlers.Callback(on_reply(i)), timeout=10.0,
                    consolidation=zenoh.ConsolidationMode.NONE)
        got["asked"] += 1
    return {"asked": got["asked"]}


def main(argv) -> int:
    import zenoh
    from services.net.zenoh_config import make_config
    endpoint, kind, args = argv[0], argv[1], json.loads(argv[2])
    got = {"bytes": 0, "replies": 0, "busy": 0, "asked": 0, "with_data": 0, "answered": 0}
    with zenoh.open(make_config("client", connect=[endpoint])) as session:
        print("ready", flush=True)
        if sys.stdin.readline().strip() != "go":
            return 1
        if kind == "start":
            out = _start(session, args["n"], args["prefix"])
        elif kind == "backlog":
            out = _backlog(session, args["n"], args["device"])
        elif kind == "history":
            out = _history(session, args["queries"], args["device"], args["spread"], got)
        else:
            raise SystemExit(f"unknown flood {kind!r}")
        print("sent", flush=True)
        sys.stdin.readline()  # "end": the operator's episode is done (replies still count until then)
        print(json.dumps({**out, **(got if kind == "history" else {})}), flush=True)
    return 0


class Flood:
    """A flood process of ``kind`` on ``endpoint``: ``go()`` starts it, ``wait_sent()`` waits
    until it has sent everything, ``end()`` returns its result."""

    def __init__(self, endpoint: str, kind: str, **args):
        from services.net.procs import ROOT, child_env
        self.proc = subprocess.Popen([sys.executable, "-m", "benchmarks.support.flood_proc", endpoint, kind,
                                      json.dumps(args)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=child_env(), cwd=ROOT)
        self._expect("ready", 120)

    def _expect(self, word: str, timeout: float) -> None:
        box: list = []
        t = threading.Thread(target=lambda: box.append(self.proc.stdout.readline()), daemon=True)
        t.start()
        t.join(timeout)
        if not box or box[0].strip() != word:
            self.proc.kill()
            raise RuntimeError(f"the flood process did not say {word!r}: {self.proc.communicate()[1][-2000:]}")

    def go(self) -> None:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()

    def wait_sent(self, timeout: float = 300) -> None:
        self._expect("sent", timeout)

    def end(self, timeout: float = 60) -> dict:
        out, err = self.proc.communicate("end\n", timeout=timeout)
        if self.proc.returncode:
            raise RuntimeError(f"the flood process failed ({self.proc.returncode}): {err[-2000:]}")
        return json.loads(out.strip().splitlines()[-1])

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
