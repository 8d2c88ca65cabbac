"""Faults made on purpose, for tests/test_faults.py and ``pathmod bench faults``.

- :class:`NetnsLink`: a network namespace joined to this one by a veth pair. A process started
  in it (``popen``) reaches this namespace only over that link; ``cut()`` sets the link down, so
  packets vanish in both directions with no FIN or RST (a blackhole: both ends only notice the
  silence, through zenoh's lease or TCP's timeouts), ``heal()`` sets it up again. Needs root and
  iproute2; names and addresses are unique per instance, and ``close()`` removes everything even
  after a failure.
- :class:`TcpRelay`: where namespaces are not permitted, a userspace TCP relay between a client
  and its router. ``hold()`` stops forwarding (the bytes wait in the kernel's buffers, nothing
  is closed), ``release()`` forwards again, ``drop()`` resets every connection (new ones are
  accepted; ``drop(refuse=S)`` closes those made in the next S seconds).
- :func:`start_router`, :func:`wait_listening`: a ``pathmod router`` process, and the moment its
  port accepts connections again (what a reconnect time is measured from).
- :func:`device_command`: ``pathmod teleop`` with the scripted device, as a separate process.
"""

from __future__ import annotations

import os
import random
import re
import secrets
import shutil
import socket
import subprocess
import sys
import threading
import time

from services.net.procs import ROOT, child_env


class NetnsError(RuntimeError):
    """The machine does not let this process make a network namespace (the reason is the text)."""


def _ip(*args, ns: str | None = None) -> None:
    argv = ["ip", *(["netns", "exec", ns, "ip"] if ns else []), *args]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=20)
    if r.returncode:
        raise NetnsError(f"`{' '.join(argv)}` failed: {r.stderr.strip() or r.returncode}")


class NetnsLink:
    """A namespace ``ns`` with a veth pair: ``host`` (this side's address) and ``guest`` (the
    namespace's), a /30 in 10.0.0.0/8 picked at random (parallel runs differ)."""

    def __init__(self):
        if os.geteuid() != 0:
            raise NetnsError("network namespaces need root (this process is not)")
        if shutil.which("ip") is None:
            raise NetnsError("network namespaces need iproute2's `ip` (not on PATH)")
        tag = secrets.token_hex(3)
        self.ns, self.outer, self.inner = f"pm-{tag}", f"pm{tag}o", f"pm{tag}i"
        self._made: list[str] = []
        try:
            _ip("netns", "add", self.ns)
            self._made.append("ns")
            _ip("link", "add", self.outer, "type", "veth", "peer", "name", self.inner)
            self._made.append("veth")
            _ip("link", "set", self.inner, "netns", self.ns)
            for _ in range(20):  # a random /30 nobody here uses yet
                b, c, d = random.randrange(64, 255), random.randrange(256), random.randrange(64) * 4
                self.host, self.guest = f"10.{b}.{c}.{d + 1}", f"10.{b}.{c}.{d + 2}"
                try:
                    _ip("addr", "add", f"{self.host}/30", "dev", self.outer)
                    break
                except NetnsError:
                    continue
            # while the link is down its connected route goes, and packets for the guest would
            # take the default route off this machine: a blackhole behind it keeps them here
            self._net = f"10.{b}.{c}.{d}/30"
            _ip("route", "add", "blackhole", self._net, "metric", "4000")
            self._made.append("route")
            _ip("link", "set", self.outer, "up")
            _ip("addr", "add", f"{self.guest}/30", "dev", self.inner, ns=self.ns)
            _ip("link", "set", self.inner, "up", ns=self.ns)
            _ip("link", "set", "lo", "up", ns=self.ns)
        except BaseException:
            self.close()
            raise

    def popen(self, argv, **kw) -> subprocess.Popen:
        """``argv`` run inside the namespace."""
        return subprocess.Popen(["ip", "netns", "exec", self.ns, *argv], **kw)

    def cut(self) -> None:
        _ip("link", "set", self.outer, "down")

    def heal(self) -> None:
        _ip("link", "set", self.outer, "up")

    def close(self) -> None:
        for what in reversed(self._made):
            try:
                _ip(*{"veth": ("link", "del", self.outer), "ns": ("netns", "del", self.ns),
                       "route": ("route", "del", "blackhole", self._net, "metric", "4000")}[what])
            except (NetnsError, subprocess.TimeoutExpired):
                pass  # deleting the namespace deletes the veth's other end too
        self._made = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class TcpRelay:
    """Listens on 127.0.0.1:``port`` and forwards each connection to ``target`` (host, port)."""

    def __init__(self, target: tuple[str, int]):
        self.target = target
        self._srv = socket.create_server(("127.0.0.1", 0))
        self.port = self._srv.getsockname()[1]
        self._open = threading.Event()
        self._open.set()
        self._lock = threading.Lock()
        self._socks: list[socket.socket] = []
        self._closed = False
        self._refuse_until = 0.0  # drop(refuse=): connections accepted before this are closed at once
        self.connections = 0  # accepted so far
        threading.Thread(target=self._accept, daemon=True, name="relay-accept").start()

    def _accept(self) -> None:
        while not self._closed:
            try:
                a, _ = self._srv.accept()
            except OSError:
                return
            if time.monotonic() < self._refuse_until:  # the router unreachable: closed at once
                a.close()
                continue
            try:
                b = socket.create_connection(self.target, timeout=5)
            except OSError:
                a.close()
                continue
            b.settimeout(None)
            with self._lock:
                self._socks += [a, b]
                self.connections += 1
            for src, dst in ((a, b), (b, a)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True, name="relay-pump").start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        import select
        try:
            while not self._closed:
                self._open.wait()
                if not select.select([src], [], [], 0.05)[0] or not self._open.is_set():
                    continue  # held: what arrives stays in the kernel's buffer, unread
                data = src.recv(65536)
                if not data:
                    break
                dst.sendall(data)
        except (OSError, ValueError):  # ValueError: select on a socket drop() closed
            pass
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def hold(self) -> None:
        self._open.clear()

    def release(self) -> None:
        self._open.set()

    def drop(self, refuse: float = 0.0) -> None:
        """Reset every connection (RST: a middlebox that forgot them), then forward again; for
        ``refuse`` seconds more, new connections are closed as soon as they are accepted (the
        router unreachable for that long)."""
        self._refuse_until = time.monotonic() + refuse
        with self._lock:
            socks, self._socks = self._socks, []
        for s in socks:
            try:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
                s.close()
            except OSError:
                pass
        self._open.set()

    def close(self) -> None:
        self._closed = True
        self._srv.close()
        self.drop()


def fill_to_the_last_byte(filename: str) -> None:
    """Append zeros to ``filename`` until its file system is full, to the last byte (a full disk)."""
    fd = os.open(filename, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    try:
        for size in (65536, 512, 1):
            try:
                while True:
                    os.write(fd, b"\0" * size)
            except OSError:
                pass
    finally:
        os.close(fd)


def wait_listening(port: int, host: str = "127.0.0.1", timeout: float = 60.0, step: float = 0.005) -> float:
    """Poll until ``host:port`` accepts a TCP connection; returns the time.monotonic() it did."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            socket.create_connection((host, port), timeout=0.5).close()
            return time.monotonic()
        except OSError:
            time.sleep(step)
    raise TimeoutError(f"nothing listens on {host}:{port} after {timeout:g} s")


def start_router(endpoints, timeout: float = 60.0) -> tuple[subprocess.Popen, float]:
    """``pathmod router`` listening on ``endpoints`` (tcp/HOST:PORT); returns the process and the
    time.monotonic() its first endpoint accepted connections."""
    argv = [sys.executable, "-m", "pathmod.cli", "router", "--no-multicast-scouting"]
    for ep in endpoints:
        argv += ["-l", ep]
    p = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=child_env(), cwd=ROOT)
    host, port = endpoints[0].split("/", 1)[1].rsplit(":", 1)
    try:
        t = wait_listening(int(port), host, timeout)
    except TimeoutError:
        p.kill()
        raise RuntimeError(f"router did not start: {p.communicate()[1].decode()[-2000:]}") from None
    return p, t


def device_command(endpoint: str, device_id: str, duration: float, linger: float = 3.0, scene: str = "walls",
                   seed: int = 1) -> list[str]:
    """``pathmod teleop`` with the scripted device at 1 kHz, a zenoh client of ``endpoint``."""
    return [sys.executable, "-m", "pathmod.cli", "teleop", "--device", "scripted", "--scene", scene,
            "--device-id", device_id, "--opt", f"duration={duration}", "--opt", f"seed={seed}", "--no-feedback",
            "--linger", str(linger), "-m", "client", "-e", endpoint, "--no-multicast-scouting"]


def samples_sent(stdout: str, device_id: str) -> int:
    """The sample count ``pathmod teleop`` prints when it ends."""
    m = re.search(rf"^{re.escape(device_id)}: (\d+) samples", stdout, re.M)
    if m is None:
        raise ValueError(f"no sample count from {device_id} in {stdout[-500:]!r}")
    return int(m.group(1))
