"""Built-in segment modification strategies. Importing this package registers them.

A new strategy is one module here (a ``Strategy`` subclass decorated with
``@register("strategy", "name")``) plus its import below. See docs/extending.md.
"""

from . import random_walk  # noqa: F401
