"""The fixed-budget Gaussian state of streaming encoders, as functions on tensors.

- :func:`propagate` (K, 3) positions by a (4, 4) ego motion -> new positions, displacement
- :func:`in_fov` which points at least one :class:`engine.Cameras` camera sees
- :func:`observation`, :func:`update_confidence`, :func:`dynamic_decay`, :func:`eligible`,
  and :func:`confidence_step` that fuses them (one Taichi pass over the slots)
- :func:`select_survivors` keep at most ``budget`` eligible slots by a policy
  ("multinomial", "topk", "opacity", "score") over stable ranks
- :func:`sample_new` exact weighted sampling of voxels without replacement
- :class:`GaussianState` composes them into one refresh per frame and hands back the
  index tensors (:class:`Refresh`) the model gathers its query features with.

Ops that have a Taichi kernel take ``backend="taichi" | "torch"``; the torch backend is
the reference. All randomness comes from the caller's ``torch.Generator``.
"""
from .buffer import NO_CLASS, GaussianState, Refresh, StateConfig
from .confidence import confidence_step, dynamic_decay, eligible, observation, update_confidence
from .motion import in_fov, propagate
from .sampling import sample_new
from .selection import POLICIES, ranks, select_survivors

__all__ = ["propagate", "in_fov", "observation", "update_confidence", "dynamic_decay", "eligible",
           "confidence_step", "ranks", "select_survivors", "POLICIES", "sample_new", "GaussianState",
           "StateConfig", "Refresh", "NO_CLASS"]
