"""Fuzzing every decoder: the targets, their valid seeds, the mutations, and the verdict on one input.

A target is one decoder as its caller uses it (``decode`` then ``fit_states`` for a repair request,
``unpack`` then ``check_info`` for a device's info, a file written then loaded for path files...).
The property, for any bytes: the decoder returns a value its callers can use (``check``: it
pickles for a worker, packs again for a file...) or raises its documented error type; never any
other exception, never a hang, never unbounded memory. ``run_one`` gives the verdict on one input.

Inputs come from ``generate(target, rnd)``: raw random bytes, or a valid seed mutated with
msgpack-structured mutations (wrong types, NaN and infinities, integers at 2**63, huge shapes,
containers nested 500-1000 levels deep, deleted and unknown fields) and byte mutations (bit flips,
truncation, splices). ``rnd`` is a ``random.Random``: the benchmark (benchmarks/fuzz.py) seeds
one per input; the tests hand in hypothesis's, so the same code runs in both. The targets and
their seeds: benchmarks/support/fuzz_targets.py.

Verdicts: ``ok`` and ``rejected`` pass; ``crash`` (another exception, or an accepted value that
its callers cannot use), ``internal`` (the documented error, but raised by a decoder's catch-all
for unexpected exceptions: a validation gap) and ``hang`` (over the time limit) fail.
"""

from __future__ import annotations

import collections
import itertools
import math
import random
import re
import signal
import struct
import time
from dataclasses import dataclass
from typing import Callable

import msgpack

VERDICTS = ("ok", "rejected", "crash", "internal", "hang")
FAILURES = ("crash", "internal", "hang")


@dataclass(frozen=True)
class Target:
    name: str
    decode: Callable[[bytes], object]  # bytes -> value; raises one of ``errors`` on bad input
    errors: tuple  # the documented error types
    seeds: Callable[[], list]  # valid inputs (bytes)
    check: Callable[[object], None] = lambda v: None  # raises if an accepted value is unusable
    structured: bool = True  # the seeds are msgpack, so structured mutations apply
    special: Callable | None = None  # (rnd, seed) -> bytes: the format's own mutation, for half the inputs


class Hang(BaseException):
    """Raised by the per-input alarm (a BaseException, so no decoder's ``except Exception`` eats it)."""


# a ProtocolError from decode()'s catch-all: an exception no validation step anticipated
_CATCH_ALL = re.compile(r"malformed \w+ message: \w+")


def run_one(target: Target, data: bytes, time_limit: float | None = None, alarm: bool = False) -> tuple[str, str]:
    """(verdict, detail) for one input; an input slower than ``time_limit`` is a hang. With
    ``alarm`` (main thread only, after ``install_alarm()``) a timer also stops a decoder stuck in
    Python code; without it (the tests: pytest-timeout owns the alarm) a hang is seen at the end."""
    t0 = time.perf_counter()
    if alarm and time_limit:
        signal.setitimer(signal.ITIMER_REAL, time_limit)
    try:
        try:
            value = target.decode(data)
        except target.errors as e:
            if _CATCH_ALL.search(str(e)):
                return "internal", f"{type(e).__name__}: {e}"[:500]
            verdict = "rejected", ""
        else:
            target.check(value)
            verdict = "ok", ""
    except Hang:
        return "hang", f"stopped after {time_limit:g} s"
    except Exception as e:  # the point of fuzzing: anything else is a finding, named
        return "crash", f"{type(e).__name__}: {e}"[:500]
    finally:
        if alarm and time_limit:
            signal.setitimer(signal.ITIMER_REAL, 0)
    took = time.perf_counter() - t0
    if time_limit and took > time_limit:  # slow C code is not interrupted, but it is seen
        return "hang", f"took {took:.3g} s"
    return verdict


def install_alarm() -> None:
    """Make the per-input alarm raise ``Hang`` (call once, from the main thread)."""
    def on_alarm(signum, frame):
        raise Hang()
    signal.signal(signal.SIGALRM, on_alarm)


# --- mutations -----------------------------------------------------------------------------
INTS = [0, 1, -1, 7, 2 ** 31 - 1, 2 ** 31, 2 ** 32, 2 ** 53 + 1, 2 ** 62, 2 ** 63 - 1, 2 ** 63, 2 ** 64 - 1, -2 ** 63]
FLOATS = [math.nan, math.inf, -math.inf, -0.0, 1e308, -1e308, 5e-324, 1e-300, 0.5]
STRS = ["", ".", "..", "../..", "/etc/passwd", "a/b", "*", "**", "$*", "?", "#", "x" * 129, "\x00", "é✓",
        "start", "stop", "get", "export", "narrow", "se3", "joints", "<f8", "<f4", "|O", ">f8"]
_NAN = struct.pack("<d", math.nan)


def deep(n: int, leaf=0):
    """A map nested ``n`` levels deep (what a hostile metadata field looks like)."""
    v = leaf
    for _ in range(n):
        v = {"a": v} if n % 2 else [v]
    return v


def random_value(rnd: random.Random, depth: int = 0):
    k = rnd.randrange(12)
    if k == 0:
        return None
    if k == 1:
        return rnd.random() < 0.5
    if k == 2:
        return rnd.choice(INTS) + (rnd.choice((-1, 0, 1)) if rnd.random() < 0.2 else 0)
    if k == 3:
        return rnd.choice(FLOATS)
    if k == 4:
        return rnd.choice(STRS)
    if k == 5:
        return rnd.randbytes(rnd.choice((0, 1, 7, 8, 56, 168, 1000)))
    if k == 6 and depth < 3:
        return [random_value(rnd, depth + 1) for _ in range(rnd.randrange(5))]
    if k == 7 and depth < 3:
        return {rnd.choice(STRS): random_value(rnd, depth + 1) for _ in range(rnd.randrange(5))}
    if k == 8:
        return deep(rnd.randrange(500, 1000))
    if k == 9:  # a big container: the decoders' count limits
        return [0] * rnd.choice((1000, 70_000)) if rnd.random() < 0.5 else {str(i): i for i in range(rnd.choice((100, 20_000)))}
    if k == 10:
        return random_array(rnd)
    return rnd.randrange(-1000, 1000)


def random_array(rnd: random.Random) -> dict:
    dtype = rnd.choice(["<f8", "<f8", "<f4", "<i8", "<u8", "<i4", ">f8", "|O", "<c16", 3])
    shape = rnd.choice([[0, 7], [3, 7], [1], [7], [2 ** 62, 7], [2 ** 31, 2 ** 31], [-1, 7], [3, 7, 1], [], [1.5, 7],
                        [True, 7], [100_001, 7], [10, 65], [10, 0], "3x7", None])
    n = 1
    for s in shape if isinstance(shape, list) else ():
        n *= s if isinstance(s, int) and 0 <= s < 10_000 else 1
    data = rnd.randbytes(min(n * 8, 100_000)) if rnd.random() < 0.7 else rnd.randbytes(rnd.randrange(64))
    return {"dtype": dtype, "shape": shape, "data": data}


def _slots(v, out: list, limit: int = 400) -> list:
    """(container, key) of every value inside ``v`` (breadth first, at most ``limit``)."""
    todo = collections.deque([v])
    while todo and len(out) < limit:
        c = todo.popleft()
        items = c.items() if isinstance(c, dict) else enumerate(c) if isinstance(c, list) else ()
        for k, x in itertools.islice(items, limit):
            out.append((c, k))
            if isinstance(x, (dict, list)):
                todo.append(x)
    return out


def _tweak(rnd: random.Random, x):
    """A nearby wrong value of the same kind."""
    if isinstance(x, bool) or x is None:
        return random_value(rnd)
    if isinstance(x, int):
        return rnd.choice([rnd.choice(INTS), x + 1, x - 1, -x, x * 2 ** 20, float(x)])
    if isinstance(x, float):
        return rnd.choice(FLOATS + [x * 1e300, -x, int(x) if math.isfinite(x) else 0])
    if isinstance(x, str):
        return rnd.choice(STRS + [x * 100, x[:-1], x + "/x", x.encode()])
    if isinstance(x, bytes):
        b = bytearray(x)
        op = rnd.randrange(4)
        if op == 0 or not b:
            return bytes(b[: rnd.randrange(len(b) + 1)]) + rnd.randbytes(rnd.randrange(3))
        if op == 1 and len(b) >= 8:  # a NaN or infinity in an array
            i = rnd.randrange(len(b) // 8) * 8
            b[i:i + 8] = _NAN if rnd.random() < 0.5 else struct.pack("<d", math.inf)
            return bytes(b)
        if op == 2:
            b[rnd.randrange(len(b))] ^= 1 << rnd.randrange(8)
            return bytes(b)
        return bytes(b) * 2
    if isinstance(x, list):
        return rnd.choice([[], x + x, x[1:], [x], x + [random_value(rnd)], x[:1] * 100])
    if isinstance(x, dict):
        if {"dtype", "shape", "data"} <= set(x):
            y = dict(x)
            f = rnd.choice(["dtype", "shape", "data"])
            y[f] = random_array(rnd)[f] if rnd.random() < 0.6 else _tweak(rnd, y[f])
            return y
        return {**x, rnd.choice(STRS): random_value(rnd)}
    return random_value(rnd)


def mutate_value(rnd: random.Random, value, n: int = 1):
    """``value`` (a decoded msgpack message, changed in place) with ``n`` structured mutations."""
    for _ in range(n):
        slots = _slots(value, [])
        if not slots:
            return random_value(rnd)
        c, k = rnd.choice(slots)
        op = rnd.randrange(10)
        if op < 5:
            c[k] = _tweak(rnd, c[k])
        elif op < 7:
            c[k] = random_value(rnd)
        elif op == 7 and isinstance(c, dict):
            del c[k]
        elif op == 8 and isinstance(c, dict):
            c[rnd.choice(STRS)] = random_value(rnd)
        else:
            c[k] = deep(rnd.randrange(500, 1000), c[k]) if rnd.random() < 0.3 else [c[k]]
    return value


def mutate_bytes(rnd: random.Random, b: bytes, n: int = 1) -> bytes:
    b = bytearray(b)
    for _ in range(n):
        op = rnd.randrange(6)
        if not b or op == 0:
            b += rnd.randbytes(rnd.randrange(1, 16))
        elif op == 1:  # truncation
            del b[rnd.randrange(len(b)):]
        elif op == 2:  # bit flips
            for _ in range(rnd.randrange(1, 4)):
                b[rnd.randrange(len(b))] ^= 1 << rnd.randrange(8)
        elif op == 3:  # an interesting byte (msgpack type markers, 0xff lengths)
            b[rnd.randrange(len(b))] = rnd.choice((0x00, 0x7F, 0x80, 0x90, 0xC0, 0xC1, 0xC4, 0xCF, 0xD3, 0xDC, 0xDD,
                                                    0xDE, 0xDF, 0xFF))
        elif op == 4:  # splice a chunk elsewhere
            i, j = sorted(rnd.randrange(len(b) + 1) for _ in range(2))
            k = rnd.randrange(len(b) + 1)
            b[k:k] = b[i:j]
        else:
            i = rnd.randrange(len(b))
            del b[i:i + rnd.randrange(1, 9)]
    return bytes(b)


def random_bytes(rnd: random.Random) -> bytes:
    n = rnd.choice((0, 1, 2, 5, 16, 64, 256, 2048))
    head = rnd.choice((b"", b"\x80", b"\x81\xa1v\x01", b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff",
                       b"\x93NUMPY", b"\xa5R"))
    return head + rnd.randbytes(n)


def generate(target: Target, rnd: random.Random, seeds: list[bytes] | None = None) -> bytes:
    """One fuzz input for ``target``: a fifth raw random bytes, the rest mutated seeds."""
    seeds = seeds if seeds is not None else target.seeds()
    if rnd.random() < 0.2:
        return random_bytes(rnd)
    seed = rnd.choice(seeds)
    if target.structured and rnd.random() < 0.75:
        try:
            v = mutate_value(rnd, msgpack.unpackb(seed, raw=False, strict_map_key=False), rnd.choice((1, 1, 2, 3)))
            out = msgpack.packb(v, use_bin_type=True)
        except (ValueError, TypeError, OverflowError):  # not packable (too deep, an int past 64 bits)
            out = seed
        return mutate_bytes(rnd, out, 1) if rnd.random() < 0.2 else out
    if target.special is not None and rnd.random() < 0.5:
        return target.special(rnd, seed)
    return mutate_bytes(rnd, seed, rnd.choice((1, 1, 2, 4)))
