"""Mapping between class-table ids and the model's class indices (the non-free classes, in id order)."""
from __future__ import annotations

import torch


class LabelSpace:
    """The model predicts over the non-free classes; "free" is implicit (index ``num_nonfree``)."""

    def __init__(self, table):
        self.table = table
        self.free = table.free_class
        self.nonfree = [c for c in range(table.num_classes) if c != self.free]
        self.num_nonfree = len(self.nonfree)
        to_index = torch.full((table.num_classes,), self.num_nonfree, dtype=torch.long)
        to_index[self.nonfree] = torch.arange(self.num_nonfree)
        self.class_to_index = to_index  # class id -> model index (free -> num_nonfree)
        self.index_to_class = torch.tensor(self.nonfree + [self.free], dtype=torch.long)
        things = set(table.thing_classes)
        self.index_is_thing = torch.tensor([c in things for c in self.nonfree] + [False])

    def to_index(self, classes: torch.Tensor) -> torch.Tensor:
        return self.class_to_index.to(classes.device)[classes]

    def to_class(self, index: torch.Tensor) -> torch.Tensor:
        return self.index_to_class.to(index.device)[index]
