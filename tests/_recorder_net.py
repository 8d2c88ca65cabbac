"""One loopback bus with a recorder on it, for the recorder's tests (test_recorder,
test_recorder_live, test_recorder_feedback): a router, the recorder's session and a device's, on
``tcp/127.0.0.1:<free port>``, each step waited for on an event, never a sleep."""

from __future__ import annotations

import contextlib

import zenoh

from conftest import free_port
from recorder.service import Recorder, RecorderSettings
from services.net.keys import Keys
from _support import wait_until
from services.net.zenoh_config import loopback_config


def recorder_seen(session, prefix="pathmod", timeout=20.0):
    """Wait until ``session`` sees the recorder's liveliness token, declared after its
    subscribers and queryables: from then on they reach it too."""
    assert wait_until(lambda: list(session.liveliness().get(Keys(prefix).alive("main", "recorder"), timeout=1.0)),
                      timeout), "the recorder's token did not appear"


def run_channels(chans, linger: float = 0.3) -> None:
    """Step the device channels ``chans`` together at 1 kHz until every device is done, then
    close each channel and its device (also when the loop fails)."""
    from recorder.teleop import run_loop
    try:
        run_loop(chans, 1000.0, linger=linger)
    finally:
        for c in chans:
            c.close()
            c.device.close()


def _matched(publisher, what: str) -> None:
    assert wait_until(lambda: publisher.matching_status.matching, 20), f"no {what} subscriber appeared"
    publisher.undeclare()


@contextlib.contextmanager
def recorder_net(store: str, *, repair_service: bool = False, replies: bool = False, **settings):
    """Yields ``{"port", "store", "rec", "dev", "srv", "replies"}``: a started ``Recorder`` with
    ``RecorderSettings(store, **settings)`` (its live worker up, when live repair is on), seen
    from the device session ``dev``. ``repair_service``: a one-worker repair service on the
    recorder's session too, subscribed to ``paths/*``. ``replies``: a list collecting what
    ``dev`` hears on ``repaired/*``, once the recorder's puts reach it."""
    from services.repair_service import RepairService, RepairServiceSettings
    port = free_port()
    with contextlib.ExitStack() as stack:
        stack.enter_context(zenoh.open(loopback_config(port, listen=True, mode="router")))
        srv = stack.enter_context(zenoh.open(loopback_config(port)))
        dev = stack.enter_context(zenoh.open(loopback_config(port)))
        got: list[bytes] = []
        if replies:
            sub = dev.declare_subscriber(Keys().repaired_all, lambda s: got.append(s.payload.to_bytes()))
            stack.callback(sub.undeclare)
        if repair_service:  # the recorder's scene directory is the service's too
            svc = RepairService(RepairServiceSettings(workers=1, log=lambda s: None,
                                                      scene_dir=settings.get("scene_dir")), srv).start()
            stack.callback(svc.close)
        rec = Recorder(srv, RecorderSettings(store, **settings)).start()
        stack.callback(rec.close)
        if rec.live.enabled:
            assert rec.live.ready.wait(60), "the live repair worker did not come up"
        recorder_seen(dev)  # the recorder's subscribers reach the device's puts
        if repair_service:
            _matched(dev.declare_publisher(Keys().paths("probe")), "paths/ (the repair service)")
        if replies:
            _matched(srv.declare_publisher(Keys().repaired("probe")), "repaired/")
        yield {"port": port, "store": store, "rec": rec, "dev": dev, "srv": srv, "replies": got}
