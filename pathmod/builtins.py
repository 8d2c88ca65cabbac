"""The one place that registers the built-in parts: importing this module registers them all.

``pathmod.modifier`` imports it, so every caller of the generic modifier (``repair``, the CLI,
the services) sees the same parts. A new built-in part is one module plus one line here; a
part outside the package registers itself when its module is imported (docs/extending.md).
"""

from . import standard_parts  # noqa: F401  (node evaluators, segmenters, segment and path evaluators)
from .strategies import random_walk, ordered_random_walk, retraction, bridge  # noqa: F401
from . import postprocess  # noqa: F401  (shortcut, partial-shortcut, reduce-vertices, smooth, resample)
from . import sweep  # noqa: F401  (sweep: the continuous-motion certificate)
