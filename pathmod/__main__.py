"""``python -m pathmod``: the ``pathmod`` command."""

import sys

from pathmod.cli import run

sys.exit(run())
