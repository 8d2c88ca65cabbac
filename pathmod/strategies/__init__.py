"""Built-in segment modification strategies. Importing this package registers them.

A new strategy is one module here (a ``Strategy`` subclass decorated with
``@register("strategy", "name")``) plus its import below. See docs/extending.md.
"""

from . import common  # noqa: F401  (the strict node evaluator)
from . import random_walk  # noqa: F401
from . import ordered_random_walk  # noqa: F401
from . import retraction  # noqa: F401
from . import bridge  # noqa: F401
from .. import simplify  # noqa: F401  (registers the post-processing stages)
