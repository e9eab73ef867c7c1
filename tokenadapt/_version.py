"""The library version, in one place (the package face and the token files read it)."""

__version__ = "0.1.0"
