"""Segment modification strategies, one module each (step 4 of the generic modifier).

A strategy is a ``Strategy`` subclass decorated with ``@register("strategy", "name")``;
``pathmod/builtins.py`` imports the built-in ones. See docs/extending.md.
"""
