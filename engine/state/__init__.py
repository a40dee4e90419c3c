"""The fixed-budget Gaussian state of streaming encoders, as functions on tensors.

- :func:`propagate` (K, 3) positions by a (4, 4) ego motion -> new positions, displacement;
  :func:`propagate_rotations` (K, 4) quaternions likewise (left-multiplied by T's rotation)
- :func:`in_fov` which points at least one :class:`engine.Cameras` camera sees
- :func:`observation`, :func:`update_confidence`, :func:`dynamic_decay` and
  :func:`confidence_step` that fuses them (one Taichi pass over the decoded slots);
  :func:`eligible` (thresholds and the pruning box, :func:`pruning_region`)
- :func:`select_survivors` keep at most ``budget`` eligible slots by a policy
  ("multinomial", "topk", "opacity", "multinomial_acc", "score") over stable ranks
- :func:`sample_new` exact weighted sampling of voxels without replacement
- :class:`GaussianState` composes them: :meth:`~GaussianState.refresh` (EMC, prune, sample)
  before decoding, :meth:`~GaussianState.with_decoded` (store, confidence) after; the
  refresh hands back the index tensors (:class:`Refresh`) the model gathers its query
  features with.

Ops that have a Taichi kernel take ``backend="taichi" | "torch"``; the torch backend is
the reference. All randomness comes from the caller's ``torch.Generator``.
"""
from ._common import pruning_region
from .buffer import NO_CLASS, GaussianState, Refresh, StateConfig
from .confidence import confidence_step, dynamic_decay, eligible, observation, update_confidence
from .motion import in_fov, propagate, propagate_rotations
from .sampling import sample_new
from .selection import POLICIES, ranks, select_survivors

__all__ = ["propagate", "propagate_rotations", "in_fov", "observation", "update_confidence", "dynamic_decay",
           "eligible", "pruning_region", "confidence_step", "ranks", "select_survivors", "POLICIES", "sample_new",
           "GaussianState", "StateConfig", "Refresh", "NO_CLASS"]
