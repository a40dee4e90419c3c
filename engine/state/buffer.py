"""``GaussianState``: the fixed budget of K slots that SGE carries from frame to frame.

One frame of the paper's state step, split where the model's decoder sits::

    refresh:      EMC (p = T mu, decoded centres) -> eligibility (rho, alpha, region)
                  -> select_survivors (at most K - M) -> sample_new (the rest) -> assemble
    (the model refines and decodes all K queries)
    with_decoded: store decoded centres, opacities, classes; confidence_step from this
                  frame's opacities and cameras (read by the next refresh's eligibility)

``refresh`` returns index tensors, so the model gathers its own torch query features the
same way (:meth:`Refresh.gather`). The slot buffers are plain tensors; the state is
immutable (every step returns a new one).
"""
import dataclasses
import functools
import math
import numbers
from typing import NamedTuple

import taichi as ti
import torch

from ..grid import VoxelGrid
from ._common import (NO_CLASS, check_backend, check_generator, check_int_tensor, pruning_region, region_bounds,
                      ti_real, validate_tensor)
from .confidence import confidence_step, eligible
from .fused import place_kernel, prune_kernel
from .motion import _check_motion, propagate
from .sampling import sample_new
from .selection import POLICIES, check_score, select_from_eligible



@dataclasses.dataclass(frozen=True)
class StateConfig:
    """The state's hyper-parameters (data; defaults are the paper's)."""

    num_slots: int = 8192     # K
    num_new: int = 2048       # M: at least this many new slots per refresh (K - M may survive)
    lam: float = 0.8          # confidence gain per observation
    lam_dist: float = 20.0    # metres; observations at this range count half
    lam_dyn: float = 0.9      # per-frame decay of dynamic-class slots
    tau_rho: float = 0.01     # eligibility thresholds: rho >= tau_rho OR alpha >= tau_alpha (either suffices)
    tau_alpha: float = 0.01
    policy: str = "multinomial"
    beta: float = 0.0         # density penalty of new-slot sampling
    margin_xy: float = 1.0    # metres the pruning region V_p extends beyond the grid in x and y
    margin_z: float = 1.0     # ... and below and above it

    def __post_init__(self):
        for name in ("num_slots", "num_new"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise TypeError(f"StateConfig.{name} must be an int, got {v!r}")
        if self.num_slots < 1:
            raise ValueError(f"StateConfig.num_slots (K) must be a positive int, got {self.num_slots!r}")
        if not 0 <= self.num_new <= self.num_slots:
            raise ValueError(f"StateConfig.num_new (M) must be an int in [0, num_slots]: K < M is not a budget, "
                             f"got K = {self.num_slots}, M = {self.num_new}")
        if self.policy not in POLICIES:
            raise ValueError(f"StateConfig.policy must be one of {POLICIES}, got {self.policy!r}")
        for name in ("lam", "lam_dist", "lam_dyn", "tau_rho", "tau_alpha", "beta", "margin_xy", "margin_z"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
                raise ValueError(f"StateConfig.{name} must be a finite number, got {v!r}")
        for name in ("lam", "lam_dyn"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"StateConfig.{name} must lie in [0, 1], got {getattr(self, name)!r}")
        if not self.lam_dist > 0:
            raise ValueError(f"StateConfig.lam_dist must be positive, got {self.lam_dist!r}")
        for name in ("margin_xy", "margin_z"):
            if getattr(self, name) < 0:
                raise ValueError(f"StateConfig.{name} must be >= 0 metres, got {getattr(self, name)!r}")


class Refresh(NamedTuple):
    """How the new state's slots came from the old one (K = num_slots, S survivors, M' = K - S new).

    - ``keep_idx``: int64 (S,), ascending indices into the OLD slots; new slot j < S is old
      slot ``keep_idx[j]``.
    - ``new_voxels``: int64 (M',), flat indices into the priority volume (row-major [x, y, z],
      as ``VoxelGrid.flat_index``; ``VoxelGrid.unflat_index`` inverts it) in draw order; new
      slot S + j starts at the centre of voxel ``new_voxels[j]``.
    - ``displacement``: (K, 3) metres, per OLD slot, p - mu: the compensated decoded centre
      p = T mu minus the decoded centre mu of the previous frame (coordinate difference; the
      feature-aware EMC reads ``displacement[keep_idx]``).
    """

    keep_idx: torch.Tensor
    new_voxels: torch.Tensor
    displacement: torch.Tensor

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
def _emc_kernel(real):
    r1, r2 = ti.types.ndarray(dtype=real, ndim=1), ti.types.ndarray(dtype=real, ndim=2)

    @ti.kernel
    def emc(means: r2, rho: r1, opac: r1, t: ti.types.ndarray(dtype=ti.f64, ndim=1), box: r1, tau_rho: real,
            tau_alpha: real, o_pos: r2, o_disp: r2, elig: ti.types.ndarray(dtype=ti.u8, ndim=1)):
        # t: the top three rows of T, row-major; the product runs in float64 as in propagate
        for i in range(means.shape[0]):
            p = ti.Vector([ti.cast(means[i, 0], ti.f64), ti.cast(means[i, 1], ti.f64), ti.cast(means[i, 2], ti.f64)])
            inside = 1
            for c in ti.static(range(3)):
                x = t[4 * c] * p[0] + t[4 * c + 1] * p[1] + t[4 * c + 2] * p[2] + t[4 * c + 3]
                xr = ti.cast(x, real)
                o_pos[i, c], o_disp[i, c] = xr, ti.cast(x - p[c], real)
                if not (xr >= box[c] and xr < box[3 + c]):
                    inside = 0
            # the paper's OR: seen well in the past (rho) or visible now (alpha), inside V_p
            elig[i] = ti.cast(inside and (rho[i] >= tau_rho or opac[i] >= tau_alpha), ti.u8)

    return emc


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
        ref_positions: (K, 3) metres, current ego frame: where each slot's query is anchored
            (a new slot's voxel centre; a survivor's compensated decoded centre T mu).
        means: (K, 3) metres: the decoded Gaussian centres (after a refresh, T mu like
            ``ref_positions`` until :meth:`with_decoded` stores this frame's).
        opacities: (K,) decoded alpha in [0, 1] (0 until decoded).
        classes: int64 (K,) argmax class ids (``NO_CLASS`` = -1 until decoded).
        rho: (K,) confidence in [0, 1], updated by :meth:`with_decoded`.
        age: int64 (K,) refreshes survived (0 for a new slot).
        slot_id: int64 (K,) persistent id, unique over the life of the state.
        next_id: the id the next new slot gets.
        fov: bool (K,) whether a camera saw the decoded centre in the last :meth:`with_decoded`
            (None before it).
    """

    _SLOTS = ("ref_positions", "means", "opacities", "classes", "rho", "age", "slot_id")

    def __init__(self, grid: VoxelGrid, config: StateConfig, ref_positions, means, opacities, classes,
                 rho, age, slot_id, next_id: int, fov=None):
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
        if fov is not None and (not isinstance(fov, torch.Tensor) or fov.dtype != torch.bool or fov.shape != (k,)):
            raise ValueError(f"fov must be None or a bool tensor of shape ({k},)")
        self.grid, self.config = grid, config
        self.ref_positions, self.means, self.opacities = ref_positions, means, opacities
        self.classes, self.rho, self.age, self.slot_id = classes, rho, age, slot_id
        self.next_id = int(next_id)
        self.fov = fov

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
        """A state of K new slots sampled from ``priority`` (X, Y, Z) = ``grid.shape`` (dtype and
        device of the state), for the first frame of a scene.

        Returns ``(state, Refresh)`` with an empty ``keep_idx`` and a (0, 3) ``displacement``.
        """
        _check_volume(priority, grid)
        if not isinstance(config, StateConfig):
            raise TypeError(f"config must be a StateConfig, got {type(config).__name__}")
        k, dtype, device = config.num_slots, priority.dtype, priority.device
        voxels = sample_new(priority, k, generator, density, config.beta, backend)
        empty = torch.zeros(0, dtype=torch.int64, device=device)
        zeros = torch.zeros(0, 3, dtype=dtype, device=device)
        blank = cls._assemble(grid, config, empty, voxels, zeros, zeros[:, 0], empty, zeros[:, 0],
                              empty, empty, 0, dtype, device, backend)
        return blank, Refresh(empty, voxels, zeros)

    def with_decoded(self, means: torch.Tensor, opacities: torch.Tensor, classes: torch.Tensor, cameras,
                     dynamic_classes=(), backend: str = "taichi") -> "GaussianState":
        """The same slots after this frame's decoder, with confidence updated from what it decoded.

        Args:
            means: (K, 3) decoded centres, metres in the current ego frame (= the cameras' world).
            opacities: (K,) decoded alpha in [0, 1].
            classes: int (K,) argmax classes.
            cameras: :class:`engine.Cameras` of this frame.
            dynamic_classes: class ids whose slots decay (the engine knows no classes).
            backend: "taichi" (one fused pass) or "torch" (the reference).

        Returns:
            A new state holding the detached centres, opacities and classes, ``rho`` after
            :func:`confidence_step` (obs = alpha / (1 + |c| / lam_dist) * in_fov(c),
            rho + lam * obs * (1 - rho), times lam_dyn for a dynamic class) and ``fov``.
        """
        k, cfg = len(self), self.config
        validate_tensor(means, "means", (k, 3), self.dtype, self.device)
        validate_tensor(opacities, "opacities", (k,), self.dtype, self.device)
        check_int_tensor(classes, "classes", (k,), self.device)
        means, opacities, classes = means.detach(), opacities.detach(), classes.detach().to(torch.int64)
        with torch.no_grad():
            rho, _, fov = confidence_step(self.rho, opacities, means, classes, cameras, dynamic_classes,
                                          cfg.lam, cfg.lam_dist, cfg.lam_dyn, backend)
        return GaussianState._make(self.grid, cfg, self.ref_positions, means, opacities, classes, rho, self.age,
                                   self.slot_id, self.next_id, fov)

    def refresh(self, ego_motion: torch.Tensor, priority: torch.Tensor, generator: torch.Generator,
                density=None, score=None, region="pruning", backend: str = "taichi", fused: bool = True):
        """One frame's state step before decoding: EMC, prune, keep at most K - M, fill the rest.

        Args:
            ego_motion: (4, 4) previous-to-current ego transform T (float64 recommended).
            priority: (X, Y, Z) = ``grid.shape`` non-negative sampling weights for new slots
                (the state's dtype and device).
            generator: torch.Generator on the state's device (all randomness).
            density: optional (X, Y, Z) for ``priority * exp(-beta * density)``.
            score: (K,) per-slot score (acc) for the "multinomial_acc" and "score" policies.
            region: the pruning box a survivor's compensated centre must lie in: "pruning"
                (default: the paper's V_p, the grid grown by ``config.margin_xy`` /
                ``margin_z``, see :func:`pruning_region`), "grid" (the grid's extent), None
                (unbounded), six numbers [x0, y0, z0, x1, y1, z1] metres or a (2, 3) tensor.
            backend: "taichi" or "torch" for every step.
            fused: on the CPU, run the Taichi backend as one fused kernel (:mod:`engine.state.fused`)
                instead of the composed kernels CUDA uses (the same function; False is for tests).

        Returns:
            ``(new_state, Refresh)``. Survivors (rho >= tau_rho or alpha >= tau_alpha, and inside
            the region; then the policy) sit at p = T mu (``ref_positions`` and ``means``), keep
            slot id, confidence, opacity and class, and grow one frame older; new slots have
            rho = 0, alpha = 0, class ``NO_CLASS``, age 0 and fresh ids.
        """
        cfg, k = self.config, len(self)
        _check_volume(priority, self.grid)
        if priority.dtype != self.dtype or priority.device != self.device:
            raise ValueError(f"priority must be {self.dtype} on {self.device} like the state, "
                             f"got {priority.dtype} on {priority.device}")
        check_backend(backend, (self.rho, "state"))
        check_generator(generator, self.device)
        check_score(score, cfg.policy, k, self.device)
        box = _region(region, self.grid, cfg)
        with torch.no_grad():
            if backend == "taichi" and self.device.type == "cpu" and fused:
                return self._refresh_fused(ego_motion, priority, generator, density, score, box)
            pos, disp, elig = self._emc(ego_motion, box, backend)
            keep = select_from_eligible(elig, self.rho, self.opacities, k - cfg.num_new, cfg.policy, generator,
                                        score, backend)
            voxels = sample_new(priority, k - keep.shape[0], generator, density, cfg.beta, backend)
            state = self._assemble(self.grid, cfg, keep, voxels, pos, self.opacities, self.classes, self.rho,
                                   self.age, self.slot_id, self.next_id, self.dtype, self.device, backend)
        return state, Refresh(keep, voxels, disp)

    _POLICY_COLUMNS = {"multinomial": (3, 4), "topk": (3, 4), "opacity": (4, 4), "multinomial_acc": (5, 4),
                       "score": (5, 5)}  # the value columns each policy ranks, in _refresh_fused's packing

    def _refresh_fused(self, ego_motion, priority, generator, density, score, box):
        """The Taichi refresh on the CPU: prune kernel, sample_new, place kernel (see engine.state.fused)."""
        rows, rows_i, keep, disp = self._prune_fused(ego_motion, generator, score, box)
        voxels = sample_new(priority, len(self) - keep.numel(), generator, density, self.config.beta, "taichi")
        return self._place_fused(rows, rows_i, voxels), Refresh(keep, voxels, disp)

    def _prune_fused(self, ego_motion, generator, score, box):
        """EMC, eligibility and policy: the survivors' rows (K, 8) and (K, 3) (first S filled), keep (S,),
        displacement (K, 3)."""
        cfg, k, dtype, device = self.config, len(self), self.dtype, self.device
        sampled = cfg.policy != "topk"
        f64 = dict(dtype=torch.float64, device=device)
        lo, hi = region_bounds(box, dtype, device)
        u = torch.rand(k, generator=generator, **f64) if sampled else torch.zeros(k, **f64)
        par = torch.cat([_check_motion(ego_motion)[:3].reshape(12).to(device), lo.double(), hi.double(),
                         torch.tensor([cfg.tau_rho, cfg.tau_alpha], dtype=dtype, device=device).double(), u,
                         torch.empty(k, **f64)])
        sc = score.detach().to(dtype) if score is not None else self.rho
        src = torch.cat([self.means, self.rho[:, None], self.opacities[:, None], sc[:, None]], 1)
        out = torch.empty(k, 11, dtype=dtype, device=device)
        work = torch.empty(8, max(k, 258), dtype=torch.int64, device=device)
        budget = k - cfg.num_new
        prune_kernel(ti_real(dtype), sampled, *self._POLICY_COLUMNS[cfg.policy])(src, par, work, out, budget)
        n = int(work[5, 0])
        if n <= budget:
            keep = work[0, :n].clone()
        else:
            mask = torch.zeros(k, dtype=torch.bool, device=device)
            mask[torch.topk(par[-k:], budget, sorted=False).indices] = True  # ascending slots without a sort
            keep = torch.nonzero(mask).flatten()
        rows = torch.empty(k, 8, dtype=dtype, device=device)
        rows_i = torch.empty(k, 3, dtype=torch.int64, device=device)
        s = keep.numel()
        torch.index_select(out[:, :8], 0, keep, out=rows[:s])
        rows_i[:s, 0] = self.classes[keep]
        rows_i[:s, 1] = self.age[keep] + 1
        rows_i[:s, 2] = self.slot_id[keep]
        return rows, rows_i, keep, out[:, 8:11]

    def _place_fused(self, rows, rows_i, voxels):
        """The new slots' rows S.. (S = K - len(voxels)) and the new state viewing the packed rows."""
        g, m, k = self.grid, voxels.numel(), len(self)
        par = torch.tensor([*g.origin, g.voxel_size, g.shape[1], g.shape[2], k - m, self.next_id],
                           dtype=torch.float64, device=self.device)
        place_kernel(ti_real(self.dtype))(voxels, par, rows, rows_i)
        return GaussianState._make(g, self.config, rows[:, 0:3], rows[:, 3:6], rows[:, 6], rows_i[:, 0], rows[:, 7],
                                   rows_i[:, 1], rows_i[:, 2], self.next_id + m)

    @classmethod
    def _make(cls, grid, config, ref_positions, means, opacities, classes, rho, age, slot_id, next_id, fov=None):
        """A state from tensors the engine made itself (the constructor's checks skipped)."""
        self = cls.__new__(cls)
        self.grid, self.config = grid, config
        self.ref_positions, self.means, self.opacities = ref_positions, means, opacities
        self.classes, self.rho, self.age, self.slot_id = classes, rho, age, slot_id
        self.next_id, self.fov = int(next_id), fov
        return self

    def _emc(self, ego_motion, box, backend="taichi"):
        """EMC and eligibility: (p = T mu (K, 3), displacement p - mu (K, 3), eligible bool (K,))."""
        cfg, k = self.config, len(self)
        if backend == "torch":
            pos, disp = propagate(self.means, ego_motion)
            return pos, disp, eligible(self.rho, self.opacities, pos, box, cfg.tau_rho, cfg.tau_alpha)
        t = _check_motion(ego_motion)[:3].reshape(12).to(self.device).contiguous()
        lo, hi = region_bounds(box, self.dtype, self.device)
        pos, disp = torch.empty_like(self.means), torch.empty_like(self.means)
        elig = torch.empty(k, dtype=torch.uint8, device=self.device)
        _emc_kernel(ti_real(self.dtype))(self.means.contiguous(), self.rho.contiguous(), self.opacities.contiguous(),
                                         t, torch.cat([lo, hi]), cfg.tau_rho, cfg.tau_alpha, pos, disp, elig)
        return pos, disp, elig.view(torch.bool)

    @classmethod
    def _assemble(cls, grid, config, keep, voxels, pos, opac, classes, rho, age, ids, next_id, dtype, device,
                  backend):
        """Survivors' rows (``pos`` becomes both ref_positions and means) then the new voxels' slots."""
        k, m = config.num_slots, voxels.shape[0]
        if backend == "torch":
            centres = grid.index_to_world(grid.unflat_index(voxels), dtype)
            fill = dict(dtype=dtype, device=device)
            ref = torch.cat([pos[keep], centres])
            out = (ref, ref.clone(),
                   torch.cat([opac[keep], torch.zeros(m, **fill)]),
                   torch.cat([classes[keep].to(torch.int64),
                              torch.full((m,), NO_CLASS, dtype=torch.int64, device=device)]),
                   torch.cat([rho[keep], torch.zeros(m, **fill)]),
                   torch.cat([age[keep] + 1, torch.zeros(m, dtype=torch.int64, device=device)]),
                   torch.cat([ids[keep], torch.arange(next_id, next_id + m, device=device)]))
        else:
            out = (torch.empty(k, 3, dtype=dtype, device=device), torch.empty(k, 3, dtype=dtype, device=device),
                   torch.empty(k, dtype=dtype, device=device), torch.empty(k, dtype=torch.int64, device=device),
                   torch.empty(k, dtype=dtype, device=device), torch.empty(k, dtype=torch.int64, device=device),
                   torch.empty(k, dtype=torch.int64, device=device))
            g = torch.tensor([*grid.origin, grid.voxel_size], dtype=dtype, device=device)
            srcs = [t.contiguous() for t in (pos, pos, opac, classes.to(torch.int64), rho, age, ids)]
            _assemble_kernel(ti_real(dtype), device.type == "cpu")(keep, voxels, *srcs, g, grid.shape[1],
                                                                   grid.shape[2], next_id, *out)
        return cls._make(grid, config, *out, next_id + m)


def _region(region, grid, config):
    """The pruning box of a ``region`` argument (see :meth:`GaussianState.refresh`)."""
    if isinstance(region, str):
        if region == "pruning":
            return pruning_region(grid, config.margin_xy, config.margin_z)
        if region == "grid":
            return grid
        raise ValueError(f"region must be 'pruning', 'grid', None, six numbers or a (2, 3) tensor, got {region!r}")
    return region


def _check_volume(priority, grid):
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid must be an engine.VoxelGrid, got {type(grid).__name__}")
    validate_tensor(priority, "priority", (None, None, None), finite=False)
    if tuple(priority.shape) != grid.shape:
        raise ValueError(f"priority must have the grid's shape {grid.shape}, got {tuple(priority.shape)}")
