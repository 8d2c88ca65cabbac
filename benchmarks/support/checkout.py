"""Other code to measure against (``--against REF`` of ``pathmod bench validity`` and ``tick``)."""

from __future__ import annotations

import contextlib
import os
import subprocess
import tempfile

#: the repository checkout holding this package
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@contextlib.contextmanager
def checkout(ref: str):
    """Yields a folder holding the code ``ref`` names: a checkout's folder as it is, or a git ref
    of this repository exported to a temporary folder (removed afterwards)."""
    if os.path.isdir(ref):
        yield os.path.abspath(ref)
        return
    with tempfile.TemporaryDirectory(prefix="pathmod-bench-") as tmp:
        archive = subprocess.run(["git", "-C", ROOT, "archive", ref], capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        yield tmp
