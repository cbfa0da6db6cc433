"""percept: learn what a person perceives from how they move."""

from recorder._version import __version__

__all__ = ["__version__"]
