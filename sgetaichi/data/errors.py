"""The data layer's exception type; it lives in :mod:`sgetaichi.errors` (shared with metrics)."""
from __future__ import annotations

from sgetaichi.errors import DatasetError

__all__ = ["DatasetError"]
