"""pathmod: repair operator-made motion paths with the generic path modifier.

Data flows one way: scene -> path -> checker -> modifier (strategies) -> repaired path.
This package never imports zenoh; the networked parts live in ``services`` and ``recorder``.
"""

__version__ = "0.1.0"
