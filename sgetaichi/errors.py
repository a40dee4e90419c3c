"""The exception types that several of sgetaichi's packages raise, in one module below them all.

``data`` and ``metrics`` raise :class:`DatasetError`, ``config`` and ``training`` raise
:class:`ConfigError`, ``training`` and the tools raise :class:`CheckpointError` and
:class:`NonFiniteError`. This module imports nothing, so any package may import it without
an import cycle; the old homes (``sgetaichi.data.errors``, ``sgetaichi.config``,
``sgetaichi.training.checkpoint``) re-export the same classes. ``sgetaichi.cli`` turns each
into one line and exit status 2.
"""
from __future__ import annotations


class DatasetError(ValueError):
    """A dataset file or record is missing, corrupt or inconsistent.

    The message always names the file or the sample and the reason, so that a
    user can find the broken item without a debugger. Subclasses ValueError so
    that generic ``except ValueError`` handlers still see it.
    """


class ConfigError(ValueError):
    """A config file or override is malformed, names an unknown key or holds a value of the wrong type."""


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, unreadable, damaged, or not a sgetaichi checkpoint."""


class NonFiniteError(FloatingPointError):
    """A tensor about to be saved (or just trained) holds NaN or infinity."""


__all__ = ["DatasetError", "ConfigError", "CheckpointError", "NonFiniteError"]
