"""Errors the library raises to say what is wrong with a user's input, in one module that imports
nothing, so any layer can raise them without importing the layer that defines scenes."""


class SceneError(ValueError):
    """A scene that cannot be loaded or does not define a usable agent."""
