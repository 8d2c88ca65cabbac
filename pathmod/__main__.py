"""``python -m pathmod``: the ``pathmod`` command."""

import sys

from pathmod.cli import main

sys.exit(main())
