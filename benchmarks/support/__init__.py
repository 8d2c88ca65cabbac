"""What several benchmarks share: checkouts to measure against, stand-in scenes, operator and
device processes, network faults, the fuzzing harness, the OMPL runner, and the flags below."""

from __future__ import annotations

import argparse


def common_args(p: argparse.ArgumentParser, *, seeds: int | None = None, scenes: str | None = None,
                seconds: str | None = None, against: bool = False) -> None:
    """The flags most benchmarks take: ``--json`` and ``--quick`` always; ``--seeds`` (default
    ``seeds``), ``--scenes`` (help: ``scenes``, the default set), ``--seconds`` (help: ``seconds``)
    and ``--against`` when given."""
    p.add_argument("--json", metavar="FILE", help="where to write the numbers as JSON")
    p.add_argument("--quick", action="store_true", help="a short run (CI smoke test)")
    if seeds is not None:
        p.add_argument("--seeds", type=int, default=seeds, help=f"number of seeds (default {seeds})")
    if scenes is not None:
        p.add_argument("--scenes", help=f"comma-separated scene names (default: {scenes})")
    if seconds is not None:
        p.add_argument("--seconds", type=float, help=seconds)
    if against:
        p.add_argument("--against", metavar="REF",
                       help="also measure this code (a git ref or a checkout's folder): before/after in one run")
