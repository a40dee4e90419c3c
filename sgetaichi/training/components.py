"""The pieces the loops build from a config, gathered so that tests can swap in doubles.

The trainer and the evaluation never import ``sgetaichi.models`` or
``sgetaichi.data`` directly; they receive a :class:`Components`. The default is
the real model and data packages; tests pass a tiny model and dataset that keep
the same interface.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from sgetaichi.classes import ClassTable, get_table

# Data format -> class table, for datasets that do not name their own.
FORMAT_TABLES = {"nuscenes": "occ3d_nuscenes", "waymo": "occ3d_waymo"}


@dataclass
class Components:
    """``build_model(model_cfg, class_table)``, ``build_dataset(**data_kwargs)``, ``collate(items)``."""

    build_model: Callable
    build_dataset: Callable
    collate: Callable
    model_defaults: dict

    @classmethod
    def default(cls) -> "Components":
        """The real model (``sgetaichi.models``) and data (``sgetaichi.data``) packages."""
        from sgetaichi import data, models

        return cls(models.build_model, data.build_dataset, data.collate, models.DEFAULTS)


def class_table_for(dataset, data_cfg: dict) -> ClassTable:
    """The dataset's class table (its ``table`` / ``class_table`` attribute), else the one of its format."""
    for name in ("table", "class_table"):
        table = getattr(dataset, name, None)
        if isinstance(table, ClassTable):
            return table
        if isinstance(table, str):
            return get_table(table)
    fmt = data_cfg.get("format")
    if fmt not in FORMAT_TABLES:
        raise ValueError(f"data.format {fmt!r} has no class table; known formats: {sorted(FORMAT_TABLES)}")
    return get_table(FORMAT_TABLES[fmt])
