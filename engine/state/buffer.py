"""``GaussianState``: the fixed budget of K slots that SGE carries from frame to frame.

A refresh composes the state operations::

    propagate (ego motion) -> confidence_step (FoV, observation, update, dynamic decay,
    eligibility) -> select_survivors (budget K - M) -> sample_new (the rest) -> assemble

and returns index tensors, so the model gathers its own torch query features the same
way (:meth:`Refresh.gather`). The slot buffers are plain tensors; the state is immutable
(every step returns a new one).
"""
import dataclasses
import functools
import math
from typing import NamedTuple

import taichi as ti
import torch

from ..grid import VoxelGrid
from ._common import check_backend, check_int_tensor, ti_real, validate_tensor
from .confidence import confidence_step
from .motion import propagate
from .sampling import sample_new
from .selection import POLICIES, select_from_eligible

NO_CLASS = -1  # class of a slot that has not been decoded yet


@dataclasses.dataclass(frozen=True)
class StateConfig:
    """The state's hyper-parameters (data; defaults as in the ``engine.state`` functions)."""

    num_slots: int = 8192     # K
    num_new: int = 2048       # M: at least this many new slots per refresh
    lam: float = 0.8          # confidence gain per observation
    lam_dist: float = 20.0    # metres; observations at this range count half
    lam_dyn: float = 0.9      # per-frame decay of dynamic-class slots
    tau_rho: float = 0.01     # eligibility thresholds
    tau_alpha: float = 0.01
    policy: str = "multinomial"
    beta: float = 0.0         # density penalty of new-slot sampling

    def __post_init__(self):
        if not (isinstance(self.num_slots, int) and self.num_slots >= 1):
            raise ValueError(f"StateConfig.num_slots must be a positive int, got {self.num_slots!r}")
        if not (isinstance(self.num_new, int) and 0 <= self.num_new <= self.num_slots):
            raise ValueError(f"StateConfig.num_new must be an int in [0, num_slots], got {self.num_new!r}")
        if self.policy not in POLICIES:
            raise ValueError(f"StateConfig.policy must be one of {POLICIES}, got {self.policy!r}")
        for name in ("lam", "lam_dyn"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"StateConfig.{name} must lie in [0, 1], got {getattr(self, name)!r}")
        if not self.lam_dist > 0:
            raise ValueError(f"StateConfig.lam_dist must be positive, got {self.lam_dist!r}")
        for name in ("tau_rho", "tau_alpha", "beta"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"StateConfig.{name} must be finite, got {getattr(self, name)!r}")


class Refresh(NamedTuple):
    """How the new state's slots came from the old one (K = num_slots, S survivors, M' = K - S new).

    - ``keep_idx``: int64 (S,), ascending indices into the OLD slots; new slot j < S is old
      slot ``keep_idx[j]``.
    - ``new_voxels``: int64 (M',), flat indices into the priority volume (row-major [x, y, z],
      as ``VoxelGrid.flat_index``) in draw order; new slot S + j starts at the centre of
      voxel ``new_voxels[j]``.
    - ``displacement``: (K, 3) metres, per OLD slot, the ego-motion displacement of its
      reference position (the feature-aware EMC reads ``displacement[keep_idx]``).
    - ``fov``: bool (K,), per OLD slot, whether a camera saw its propagated centre.
    """

    keep_idx: torch.Tensor
    new_voxels: torch.Tensor
    displacement: torch.Tensor
    fov: torch.Tensor

    def gather(self, old: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
        """Per-slot tensor of the new state: ``cat([old[keep_idx], new])``.

        ``old`` (K, ...) is indexed like the old slots, ``new`` (M', ...) like ``new_voxels``.
        Differentiable w.r.t. both.
        """
        if new.shape[0] != self.new_voxels.shape[0]:
            raise ValueError(f"new must have {self.new_voxels.shape[0]} rows (one per new voxel), "
                             f"got {new.shape[0]}")
        return torch.cat([old[self.keep_idx], new], dim=0)


@functools.cache
def _assemble_kernel(real, serial: bool):
    r1, r2 = ti.types.ndarray(dtype=real, ndim=1), ti.types.ndarray(dtype=real, ndim=2)
    i1 = ti.types.ndarray(dtype=ti.i64, ndim=1)

    @ti.kernel
    def assemble(keep: i1, voxels: i1, ref: r2, means: r2, opac: r1, cls: i1, rho: r1, age: i1, ids: i1,
                 grid: r1, ny: ti.i64, nz: ti.i64, next_id: ti.i64,
                 o_ref: r2, o_means: r2, o_opac: r1, o_cls: i1, o_rho: r1, o_age: i1, o_ids: i1):
        ti.loop_config(serialize=serial)
        for j in range(keep.shape[0]):
            s = keep[j]
            for c in ti.static(range(3)):
                o_ref[j, c], o_means[j, c] = ref[s, c], means[s, c]
            o_opac[j], o_cls[j], o_rho[j] = opac[s], cls[s], rho[s]
            o_age[j], o_ids[j] = age[s] + 1, ids[s]
        ti.loop_config(serialize=serial)
        for j in range(voxels.shape[0]):
            d = keep.shape[0] + j
            v = voxels[j]
            index = ti.Vector([v // (ny * nz), (v // nz) % ny, v % nz])
            for c in ti.static(range(3)):
                x = grid[c] + (ti.cast(index[c], real) + 0.5) * grid[3]
                o_ref[d, c], o_means[d, c] = x, x
            o_opac[d], o_cls[d], o_rho[d] = 0.0, NO_CLASS, 0.0
            o_age[d], o_ids[d] = 0, next_id + j

    return assemble


class GaussianState:
    """K slots of the streaming scene state (all tensors on one device, one float dtype).

    Attributes (K = ``config.num_slots``):
        ref_positions: (K, 3) metres, current ego frame: where each slot's query is anchored.
        means: (K, 3) metres: the decoded Gaussian centres (equal to ``ref_positions`` until decoded).
        opacities: (K,) decoded alpha in [0, 1] (0 until decoded).
        classes: int64 (K,) predicted class ids (``NO_CLASS`` = -1 until decoded).
        rho: (K,) confidence in [0, 1].
        age: int64 (K,) refreshes survived (0 for a new slot).
        slot_id: int64 (K,) persistent id, unique over the life of the state.
        next_id: the id the next new slot gets.
    """

    _SLOTS = ("ref_positions", "means", "opacities", "classes", "rho", "age", "slot_id")

    def __init__(self, grid: VoxelGrid, config: StateConfig, ref_positions, means, opacities, classes,
                 rho, age, slot_id, next_id: int):
        if not isinstance(grid, VoxelGrid):
            raise TypeError(f"grid must be an engine.VoxelGrid, got {type(grid).__name__}")
        if not isinstance(config, StateConfig):
            raise TypeError(f"config must be a StateConfig, got {type(config).__name__}")
        k = config.num_slots
        validate_tensor(ref_positions, "ref_positions", (k, 3))
        dtype, device = ref_positions.dtype, ref_positions.device
        validate_tensor(means, "means", (k, 3), dtype, device)
        for name, t in (("opacities", opacities), ("rho", rho)):
            validate_tensor(t, name, (k,), dtype, device)
        for name, t in (("classes", classes), ("age", age), ("slot_id", slot_id)):
            check_int_tensor(t, name, (k,), device)
        self.grid, self.config = grid, config
        self.ref_positions, self.means, self.opacities = ref_positions, means, opacities
        self.classes, self.rho, self.age, self.slot_id = classes, rho, age, slot_id
        self.next_id = int(next_id)

    def __len__(self) -> int:
        return self.config.num_slots

    def __repr__(self) -> str:
        return f"GaussianState(K={len(self)}, M={self.config.num_new}, dtype={self.dtype}, device={self.device})"

    @property
    def dtype(self) -> torch.dtype:
        return self.ref_positions.dtype

    @property
    def device(self) -> torch.device:
        return self.ref_positions.device

    @classmethod
    def fresh(cls, priority: torch.Tensor, grid: VoxelGrid, generator: torch.Generator,
              config: StateConfig = StateConfig(), density=None, backend: str = "taichi"):
        """A state of K new slots sampled from ``priority`` (X, Y, Z) = ``grid.shape``.

        Returns ``(state, Refresh)`` with an empty ``keep_idx``.
        """
        _check_volume(priority, grid)
        k, dtype, device = config.num_slots, priority.dtype, priority.device
        voxels = sample_new(priority, k, generator, density, config.beta, backend)
        empty = torch.zeros(0, dtype=torch.int64, device=device)
        zeros = torch.zeros(0, 3, dtype=dtype, device=device)
        blank = cls._assemble(grid, config, empty, voxels, zeros, zeros, zeros[:, 0], empty, zeros[:, 0],
                              empty, empty, 0, dtype, device, backend)
        return blank, Refresh(empty, voxels, zeros, torch.zeros(0, dtype=torch.bool, device=device))

    def with_decoded(self, means: torch.Tensor, opacities: torch.Tensor, classes: torch.Tensor) -> "GaussianState":
        """The same slots with the decoder's centres (K, 3), opacities (K,) and classes (K,) (detached)."""
        k = len(self)
        validate_tensor(means, "means", (k, 3), self.dtype, self.device)
        validate_tensor(opacities, "opacities", (k,), self.dtype, self.device)
        check_int_tensor(classes, "classes", (k,), self.device)
        if bool(((opacities < 0) | (opacities > 1)).any()):
            raise ValueError("opacities must lie in [0, 1]")
        return GaussianState(self.grid, self.config, self.ref_positions, means.detach(), opacities.detach(),
                             classes.to(torch.int64), self.rho, self.age, self.slot_id, self.next_id)

    def refresh(self, ego_motion: torch.Tensor, cameras, priority: torch.Tensor, generator: torch.Generator,
                dynamic_classes=(), density=None, score=None, region="grid", backend: str = "taichi"):
        """One frame: move, update confidence, keep at most K - M slots, fill the rest with new ones.

        Args:
            ego_motion: (4, 4) previous-to-current ego transform.
            cameras: :class:`engine.Cameras` of the current frame, world = current ego frame; the FoV
                and region tests use the propagated decoded centres (``means``).
            priority: (X, Y, Z) = ``grid.shape`` non-negative sampling weights for new slots.
            generator: torch.Generator on the state's device (all randomness).
            dynamic_classes: class ids whose slots decay (the engine knows no classes).
            density: optional (X, Y, Z) for ``priority * exp(-beta * density)``.
            score: (K,) per-slot score for the "score" policy.
            region: survivors' box; "grid" (default) is the grid's extent, None is unbounded.
            backend: "taichi" or "torch" for every step.

        Returns:
            ``(new_state, Refresh)``. Survivors keep slot id and (updated, decayed) confidence,
            and their age grows by one; new slots have rho = 0, age = 0, fresh ids.
        """
        cfg, k = self.config, len(self)
        _check_volume(priority, self.grid)
        if priority.dtype != self.dtype or priority.device != self.device:
            raise ValueError(f"priority must be {self.dtype} on {self.device} like the state, "
                             f"got {priority.dtype} on {priority.device}")
        check_backend(backend, (self.rho, "state"))
        with torch.no_grad():
            ref, disp = propagate(self.ref_positions, ego_motion)
            means, _ = propagate(self.means, ego_motion)
            rho, _, fov, elig = confidence_step(
                self.rho, self.opacities, means, self.classes, cameras, dynamic_classes,
                _region(region, self.grid), cfg.lam, cfg.lam_dist, cfg.lam_dyn,
                cfg.tau_rho, cfg.tau_alpha, backend)
            if cfg.policy == "score":
                if score is None:
                    raise ValueError("policy 'score' needs a score tensor (K,)")
                validate_tensor(score, "score", (k,), device=self.device)
            keep = select_from_eligible(elig, rho, self.opacities, k - cfg.num_new, cfg.policy, generator,
                                        score, backend)
            voxels = sample_new(priority, k - keep.shape[0], generator, density, cfg.beta, backend)
            state = self._assemble(self.grid, cfg, keep, voxels, ref, means, self.opacities, self.classes,
                                   rho, self.age, self.slot_id, self.next_id, self.dtype, self.device, backend)
        return state, Refresh(keep, voxels, disp, fov)

    @classmethod
    def _assemble(cls, grid, config, keep, voxels, ref, means, opac, classes, rho, age, ids, next_id,
                  dtype, device, backend):
        k, m = config.num_slots, voxels.shape[0]
        if backend == "torch":
            centres = grid.index_to_world(grid.unflat_index(voxels), dtype)
            fill = dict(dtype=dtype, device=device)
            out = (torch.cat([ref[keep], centres]), torch.cat([means[keep], centres]),
                   torch.cat([opac[keep], torch.zeros(m, **fill)]),
                   torch.cat([classes[keep].to(torch.int64), torch.full((m,), NO_CLASS, dtype=torch.int64, device=device)]),
                   torch.cat([rho[keep], torch.zeros(m, **fill)]),
                   torch.cat([age[keep] + 1, torch.zeros(m, dtype=torch.int64, device=device)]),
                   torch.cat([ids[keep], torch.arange(next_id, next_id + m, device=device)]))
        else:
            out = (torch.empty(k, 3, dtype=dtype, device=device), torch.empty(k, 3, dtype=dtype, device=device),
                   torch.empty(k, dtype=dtype, device=device), torch.empty(k, dtype=torch.int64, device=device),
                   torch.empty(k, dtype=dtype, device=device), torch.empty(k, dtype=torch.int64, device=device),
                   torch.empty(k, dtype=torch.int64, device=device))
            g = torch.tensor([*grid.origin, grid.voxel_size], dtype=dtype, device=device)
            srcs = [t.contiguous() for t in (ref, means, opac, classes.to(torch.int64), rho, age, ids)]
            _assemble_kernel(ti_real(dtype), device.type == "cpu")(keep, voxels, *srcs, g, grid.shape[1], grid.shape[2], next_id, *out)
        return cls(grid, config, *out, next_id + m)


def _region(region, grid):
    if isinstance(region, str):
        if region != "grid":
            raise ValueError(f"region must be 'grid', None, six numbers or a (2, 3) tensor, got {region!r}")
        return grid
    return region


def _check_volume(priority, grid):
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid must be an engine.VoxelGrid, got {type(grid).__name__}")
    validate_tensor(priority, "priority", (None, None, None), finite=False)
    if tuple(priority.shape) != grid.shape:
        raise ValueError(f"priority must have the grid's shape {grid.shape}, got {tuple(priority.shape)}")
