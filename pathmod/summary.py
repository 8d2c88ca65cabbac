"""The result of a repair in one typed shape, from the library to the wire and into the recorder.

``RepairReport.summary()`` makes a ``RepairSummary``; the repair service's reply carries its
``to_plain()`` map (services/net/protocol.py), a client or the recorder gets it back with
``from_plain()``, and ``pathmod.cli.repair_report_text`` prints it. ``to_plain`` gives only
msgpack/JSON types; ``from_plain`` checks every field and raises ValueError, so it is safe on
data from the network.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from .metrics import PathMetrics


@dataclass(frozen=True)
class RepairSummary:
    """What a repair did.

    accepted: the path evaluator accepted the result. strategy: the strategy whose path was
    accepted (None if none was). before/after: metrics of the input and of the result (after is
    None only for an empty result). strict_valid: the result re-checked at 4x finer resolution
    (None: not re-checked).
    checks: validity checks spent; seconds: time in the modifier. reasons: why the result was not
    accepted. attempts: one map per strategy tried (strategy, accepted, reasons, checks, seconds,
    segments: the modified segments' reports). postprocess: one map per stage (stage,
    length_before, length_after, kept, ...). quality: optional, ``RepairReport.quality``.
    checks_by_stage: where ``checks`` went, stage name -> checks, in the order they ran
    (``pathmod.modifier.stage_checks``; the input's metrics first).
    """

    accepted: bool
    strategy: str | None
    before: PathMetrics
    after: PathMetrics | None
    strict_valid: bool | None  # None: not re-checked
    checks: int
    seconds: float
    reasons: tuple[str, ...] = ()
    attempts: tuple[dict, ...] = ()
    postprocess: tuple[dict, ...] = ()
    quality: dict | None = None
    checks_by_stage: dict | None = None

    def to_plain(self) -> dict:
        from .codec import to_plain
        out = {"accepted": bool(self.accepted), "strategy": self.strategy, "before": self.before.as_dict(),
               "after": self.after.as_dict() if self.after is not None else None,
               "strict_valid": self.strict_valid if self.strict_valid is None else bool(self.strict_valid), "checks": int(self.checks), "seconds": float(self.seconds),
               "reasons": list(self.reasons), "attempts": to_plain(list(self.attempts)),
               "postprocess": to_plain(list(self.postprocess))}
        if self.quality is not None:
            out["quality"] = to_plain(self.quality)
        if self.checks_by_stage is not None:
            out["checks_by_stage"] = {str(k): int(v) for k, v in self.checks_by_stage.items()}
        return out

    @classmethod
    def from_plain(cls, m: Any) -> "RepairSummary":
        """The summary in ``m`` (what ``to_plain`` gives); ValueError naming the bad field."""
        if not isinstance(m, dict):
            raise ValueError(f"a repair summary is a map, got {type(m).__name__}")
        strategy = m.get("strategy")
        if strategy is not None and not isinstance(strategy, str):
            raise ValueError("summary 'strategy' must be a string or null")
        seconds = _get(m, "seconds", (int, float))
        if not math.isfinite(seconds) or seconds < 0:
            raise ValueError("summary 'seconds' must be a finite number >= 0")
        reasons = _get(m, "reasons", list, [])
        if not all(isinstance(r, str) for r in reasons):
            raise ValueError("summary 'reasons' must be a list of strings")
        lists = {k: _get(m, k, list, []) for k in ("attempts", "postprocess")}
        for k, v in lists.items():
            if not all(isinstance(x, dict) for x in v):
                raise ValueError(f"summary {k!r} must be a list of maps")
        quality = m.get("quality")
        if quality is not None and not isinstance(quality, dict):
            raise ValueError("summary 'quality' must be a map or null")
        strict = m.get("strict_valid")
        if strict is not None and not isinstance(strict, bool):
            raise ValueError("summary 'strict_valid' must be a boolean or null")
        by_stage = m.get("checks_by_stage")
        if by_stage is not None and not (isinstance(by_stage, dict) and all(
                isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool) for k, v in by_stage.items())):
            raise ValueError("summary 'checks_by_stage' must be a map of stage name to integer")
        after = m.get("after")
        return cls(_get(m, "accepted", bool), strategy, _metrics(_get(m, "before", dict), "before"),
                   None if after is None else _metrics(after, "after"), strict,
                   _get(m, "checks", int), float(seconds), tuple(reasons), tuple(lists["attempts"]),
                   tuple(lists["postprocess"]), quality, by_stage)


_MISSING = object()


def _get(m: dict, key: str, types, default=_MISSING):
    v = m.get(key, _MISSING)
    if v is _MISSING or v is None:
        if default is _MISSING:
            raise ValueError(f"summary is missing {key!r}")
        return default
    bad_bool = isinstance(v, bool) and bool not in (types if isinstance(types, tuple) else (types,))
    if bad_bool or not isinstance(v, types):
        raise ValueError(f"summary {key!r} has the wrong type ({type(v).__name__})")
    return v


def _metrics(m, what: str) -> PathMetrics:
    if not isinstance(m, dict):
        raise ValueError(f"summary {what!r} must be a map of path metrics")
    kw = {}
    for f in fields(PathMetrics):
        v = m.get(f.name)
        if v is None and f.name not in ("length", "nodes"):  # not measured: the time budget ran out
            kw[f.name] = None
            continue
        ok = isinstance(v, bool) if str(f.type).startswith("bool") or f.type is bool else (
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v))
        if not ok:
            raise ValueError(f"summary {what!r}: {f.name!r} must be a {f.type}, got {v!r}")
        kw[f.name] = v
    return PathMetrics(**kw)
