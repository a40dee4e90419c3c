"""The one exception type the data layer raises for bad input."""
from __future__ import annotations


class DatasetError(ValueError):
    """A dataset file or record is missing, corrupt or inconsistent.

    The message always names the file or the sample and the reason, so that a
    user can find the broken item without a debugger. Subclasses ValueError so
    that generic ``except ValueError`` handlers still see it.
    """
