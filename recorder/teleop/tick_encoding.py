"""The two messages a device sends every tick, packed with a layout made once per channel.

``messages.encode_sample`` and ``encode_feedback`` build a dict and let msgpack walk it: 4.4 and
6.7 us hot, about 35 us the two in a paced 1 kHz loop whose caches the rest of the machine has cooled
(``pathmod bench tick``). What changes from tick to tick is a few numbers and two or three
float64 vectors of a fixed size, so :class:`TickEncoder` precomputes everything else (the map
header, the keys, the device id, the run, the arrays' dtype and shape) and packs each message
with one ``struct.Struct.pack`` call (0.7 and 1.6 us hot, against 4.4 and 6.7).

The bytes are an ordinary msgpack map, decoded by the same strict decoders as before
(``messages.decode_sample`` / ``decode_feedback``) into the same map: integers are always packed
as uint64 (``0xcf``, msgpack lets a packer choose any width) and floats as float64, keys in the
generic encoders' order (tests/test_tick_encoding.py compares the decoded maps). Anything the
layout does not cover (another dimension or dtype, a missing proxy, a feedback without gradient,
a number out of range) goes through the generic encoder, so the fast path never changes what is
sent, only what it costs.
"""

from __future__ import annotations

import math
import struct

import msgpack
import numpy as np

from services.net import capture as messages

_F8 = np.dtype("<f8")
_EMPTY_LIST = b"\x90"


def _mp(x) -> bytes:
    return msgpack.packb(x, use_bin_type=True)


def _array_head(n: int) -> bytes:
    """An array map's bytes up to its data (``encode_array`` of a float64 ``(n,)`` vector)."""
    return b"\x83" + _mp("dtype") + _mp("<f8") + _mp("shape") + _mp([n]) + _mp("data") + b"\xc4" + bytes([8 * n])


class TickEncoder:
    """Sample and feedback encoders for one device channel (``device`` id, ``run``, ``dim`` of
    its configurations, and whether its samples carry a proxy). ``sample`` and ``feedback`` take
    what ``messages.encode_sample`` and ``encode_feedback`` take, without the fixed parts."""

    def __init__(self, device: str, run: int, dim: int, proxy: bool):
        if not 0 < dim <= 31:  # bin8 length and a fixmap of arrays: far beyond any device here
            raise ValueError(f"a tick layout takes dimensions 1..31, not {dim}")
        self.device, self.run, self.dim, self.with_proxy = device, int(run), int(dim), bool(proxy)
        head = (bytes([0x80 | (11 if proxy else 10)]) + _mp("v") + _mp(messages.VERSION) + _mp("type") + _mp("sample")
                + _mp("device") + _mp(device) + _mp("run") + b"\xcf" + struct.pack(">Q", self.run) + _mp("seq") + b"\xcf")
        arr = _array_head(dim)
        # the sample: head, seq, t_mono, t_wall, buttons, q[, proxy], events (packed apart: rarely any)
        self._s = [head, _mp("t_mono") + b"\xcf", _mp("t_wall") + b"\xcf", _mp("buttons") + b"\xcf", _mp("q") + arr]
        if proxy:
            self._s.append(_mp("proxy") + arr)
        self._s.append(_mp("events"))
        n8 = 8 * dim
        fmt = (f">{len(self._s[0])}sQ{len(self._s[1])}sQ{len(self._s[2])}sQ{len(self._s[3])}sQ"
               f"{len(self._s[4])}s{n8}s" + (f"{len(self._s[5])}s{n8}s" if proxy else "") + f"{len(self._s[-1])}s")
        self._sample = struct.Struct(fmt)
        self._fb = None  # the feedback layout, made from the first feedback (its pull's dimension)

    # --- the sample ---------------------------------------------------------------------------
    def sample(self, seq: int, t_mono_ns: int, t_wall_ns: int, q, buttons: int = 0, events=(), proxy=None) -> bytes:
        if (type(q) is np.ndarray and q.dtype == _F8 and q.shape == (self.dim,)
                and (proxy is None) != self.with_proxy
                and (proxy is None or (type(proxy) is np.ndarray and proxy.dtype == _F8 and proxy.shape == (self.dim,)))):
            s = self._s
            try:
                if self.with_proxy:
                    raw = self._sample.pack(s[0], seq, s[1], t_mono_ns, s[2], t_wall_ns, s[3], buttons, s[4],
                                            q.tobytes(), s[5], proxy.tobytes(), s[6])
                else:
                    raw = self._sample.pack(s[0], seq, s[1], t_mono_ns, s[2], t_wall_ns, s[3], buttons, s[4],
                                            q.tobytes(), s[5])
            except struct.error:  # a number below 0 or beyond 64 bits: the generic encoder says what
                raw = None
            if raw is not None:
                return raw + (_mp(list(events)) if events else _EMPTY_LIST)
        return messages.encode_sample(self.device, seq, t_mono_ns, t_wall_ns, q, buttons, events, self.run, proxy=proxy)

    # --- the feedback -------------------------------------------------------------------------
    def _feedback_layout(self, pull_dim: int):
        """Two structs (distance a float or None), each with its constant chunks."""
        arr_p, arr_g = _array_head(self.dim), _array_head(pull_dim)
        f8 = b"\xcb"
        head = (b"\x8f" + _mp("v") + _mp(messages.VERSION) + _mp("type") + _mp("feedback") + _mp("device")
                + _mp(self.device) + _mp("seq") + b"\xcf")
        mid = (_mp("t_mono") + b"\xcf", _mp("depth") + f8, _mp("normal") + b"\x93" + f8, f8, f8)
        out = {}
        for has_distance in (True, False):
            tail = _mp("distance") + (f8 if has_distance else b"\xc0")
            rest = (_mp("in_contact"), _mp("proxy") + arr_p, _mp("pull") + arr_g, _mp("searches") + b"\xcf",
                    _mp("checks") + b"\xcf", _mp("margin") + f8, _mp("gradient") + arr_g)
            chunks = (head, *mid, tail, *rest)
            fmt = (f">{len(head)}sQ{len(mid[0])}sQ{len(mid[1])}sd{len(mid[2])}sd{len(mid[3])}sd{len(mid[4])}sd"
                   f"{len(tail)}s" + ("d" if has_distance else "") + f"{len(rest[0])}sB"
                   f"{len(rest[1])}s{8 * self.dim}s{len(rest[2])}s{8 * pull_dim}s{len(rest[3])}sQ{len(rest[4])}sQ"
                   f"{len(rest[5])}sd{len(rest[6])}s{8 * pull_dim}s")
            out[has_distance] = (struct.Struct(fmt), chunks)
        return pull_dim, out

    def feedback(self, seq: int, t_mono_ns: int, result) -> bytes:
        """``messages.encode_feedback(device, seq, t_mono_ns, result)``, from the layout."""
        pull, proxy, grad, normal = result.pull, result.proxy, getattr(result, "gradient", None), result.normal
        n = len(pull) if type(pull) is np.ndarray else -1
        if (self._fb is None or self._fb[0] != n) and 0 < n <= 31:
            self._fb = self._feedback_layout(n)
        if (self._fb is not None and self._fb[0] == n and pull.dtype == _F8 and type(grad) is np.ndarray
                and grad.dtype == _F8 and grad.shape == (n,) and type(proxy) is np.ndarray and proxy.dtype == _F8
                and proxy.shape == (self.dim,) and len(normal) == 3):
            d = result.distance
            (S, c) = self._fb[1][not math.isinf(d)]
            x, y, z = normal
            try:
                if math.isinf(d):
                    return S.pack(c[0], seq, c[1], t_mono_ns, c[2], result.depth, c[3], x, c[4], y, c[5], z,
                                  c[6], c[7], 0xc3 if result.in_contact else 0xc2, c[8], proxy.tobytes(),
                                  c[9], pull.tobytes(), c[10], result.searches, c[11], result.checks,
                                  c[12], result.margin, c[13], grad.tobytes())
                return S.pack(c[0], seq, c[1], t_mono_ns, c[2], result.depth, c[3], x, c[4], y, c[5], z,
                              c[6], d, c[7], 0xc3 if result.in_contact else 0xc2, c[8], proxy.tobytes(),
                              c[9], pull.tobytes(), c[10], result.searches, c[11], result.checks,
                              c[12], result.margin, c[13], grad.tobytes())
            except struct.error:
                pass
        return messages.encode_feedback(self.device, seq, t_mono_ns, result)
