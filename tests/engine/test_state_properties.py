"""Property test of engine.state: thousands of random refreshes keep the state's invariants,
and the Taichi and torch backends stay equal step for step (issue 15, section 4).

Plain loops over a seeded torch.Generator (no hypothesis): every case is reproducible from
its printed seed. Small K (8..64) and a small grid keep the whole file to seconds.
"""
import math

import pytest
import torch

from engine import Cameras, GaussianState, VoxelGrid
from engine.state import POLICIES, StateConfig, eligible, pruning_region

F64 = torch.float64
GRID = VoxelGrid((-4.0, -4.0, -1.0), 0.5, (16, 16, 4))
CHAINS, STEPS = 40, 25  # 1000 refreshes (and decodes) per backend, 2000 in all
DYN = [1, 3]


def _cameras():
    """Three cameras at the ego origin looking outwards around z (they cover part of the ring)."""
    intr = torch.tensor([[8.0, 0, 8], [0, 8, 4], [0, 0, 1]], dtype=F64).repeat(3, 1, 1)
    w2c = []
    for c in range(3):
        a = 2 * math.pi * c / 3
        t = torch.eye(4, dtype=F64)
        t[:3, :3] = torch.tensor([[math.sin(a), -math.cos(a), 0], [0, 0, -1], [math.cos(a), math.sin(a), 0]], dtype=F64)
        w2c.append(t)
    return Cameras(intr, torch.stack(w2c), 16, 8)


def _rand(g, *shape):
    return torch.rand(shape, generator=g, dtype=F64)


def _motion(g):
    """A random rigid motion: any yaw, small roll and pitch, up to 3 m of translation (sometimes none)."""
    kind = int(torch.randint(0, 4, (1,), generator=g))
    if kind == 0:
        return torch.eye(4, dtype=F64)
    yaw, roll, pitch = [float(v) for v in (_rand(g, 3) - 0.5) * torch.tensor([2 * math.pi, 0.2, 0.2], dtype=F64)]
    rz = torch.tensor([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]], dtype=F64)
    rx = torch.tensor([[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]], dtype=F64)
    ry = torch.tensor([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]],
                      dtype=F64)
    t = torch.eye(4, dtype=F64)
    t[:3, :3] = rz @ ry @ rx if kind != 1 else torch.eye(3, dtype=F64)
    t[:3, 3] = (_rand(g, 3) - 0.5) * 6 * (kind != 2)
    return t


def _priority(g):
    kind = int(torch.randint(0, 4, (1,), generator=g))
    p = _rand(g, *GRID.shape)
    if kind == 0:
        return p
    if kind == 1:
        return p * (_rand(g, *GRID.shape) > 0.5)
    if kind == 2:  # fewer positive voxels than some M: the uniform rest is drawn
        return p * (_rand(g, *GRID.shape) > 0.995)
    return torch.zeros(GRID.shape, dtype=F64)


def _opacities(g, k):
    a = _rand(g, k) ** 2
    a[_rand(g, k) < 0.1] = 0.0
    a[_rand(g, k) < 0.05] = 1.0
    return a


def _config(g):
    k = int(torch.randint(8, 65, (1,), generator=g))
    m = int(torch.randint(0, k + 1, (1,), generator=g))
    policy = POLICIES[int(torch.randint(0, len(POLICIES), (1,), generator=g))]
    tau_rho, tau_alpha = [float(v) for v in _rand(g, 2) * 0.1]
    margin_xy, margin_z = [float(v) for v in _rand(g, 2) * 2]
    return StateConfig(num_slots=k, num_new=m, policy=policy, tau_rho=tau_rho, tau_alpha=tau_alpha,
                       margin_xy=margin_xy, margin_z=margin_z)


def _check_invariants(old, new, info, motion, cfg, step):
    k, keep, vox = cfg.num_slots, info.keep_idx, info.new_voxels
    s, m = keep.numel(), vox.numel()
    assert len(new) == k and s + m == k and m >= cfg.num_new and s <= k - cfg.num_new
    for name in GaussianState._SLOTS:
        assert getattr(new, name).shape[0] == k, name
    # survivors ascending, unique, eligible; all of them while they fit in the budget
    assert bool((keep[1:] > keep[:-1]).all()) and (s == 0 or 0 <= int(keep[0]) and int(keep[-1]) < k)
    p = new.means[:s]
    elig = eligible(old.rho, old.opacities, (old.means.double() @ motion[:3, :3].T + motion[:3, 3]).to(old.dtype),
                    pruning_region(GRID, cfg.margin_xy, cfg.margin_z), cfg.tau_rho, cfg.tau_alpha)
    assert bool(elig[keep].all())
    assert s == min(int(elig.sum()), k - cfg.num_new)
    assert torch.equal(p, new.ref_positions[:s]) and info.displacement.shape == (k, 3)
    # ids unique over the life of the state; new ids consecutive
    assert new.slot_id.unique().numel() == k and int(new.slot_id.min()) >= 0
    assert torch.equal(new.slot_id[:s], old.slot_id[keep])
    assert torch.equal(new.slot_id[s:], torch.arange(old.next_id, old.next_id + m)) and new.next_id == old.next_id + m
    # ages: survivors one older, new ones 0, never older than the number of refreshes
    assert torch.equal(new.age[:s], old.age[keep] + 1) and bool((new.age[s:] == 0).all())
    assert int(new.age.min()) >= 0 and int(new.age.max()) <= step + 1
    # new voxels distinct and inside the grid
    assert vox.unique().numel() == m and (m == 0 or (0 <= int(vox.min()) and int(vox.max()) < GRID.num_voxels))
    for t in (new.rho, new.opacities):
        assert bool(((t >= 0) & (t <= 1)).all())


def _chain(seed):
    """One random chain, both backends in lockstep from generators of the same seed."""
    g = torch.Generator().manual_seed(seed)  # the test's own randomness
    cfg = _config(g)
    fused = seed % 4 != 0  # a quarter of the chains run the composed Taichi kernels (CUDA's path)
    gens = {b: torch.Generator().manual_seed(seed + 1) for b in ("taichi", "torch")}
    cams = _cameras()
    prio = _priority(g)
    states = {b: GaussianState.fresh(prio, GRID, gens[b], cfg, backend=b)[0] for b in gens}
    refreshes = 0
    for step in range(STEPS):
        k = cfg.num_slots
        means = states["torch"].ref_positions + (_rand(g, k, 3) - 0.5) * 2
        alpha, classes = _opacities(g, k), torch.randint(-1, 5, (k,), generator=g)
        score = torch.round(_rand(g, k) * 8) / 8  # ties on purpose
        motion, prio = _motion(g), _priority(g)
        out = {}
        for b in gens:
            dec = states[b].with_decoded(means, alpha, classes, cams, DYN, backend=b)
            assert bool(((dec.rho >= 0) & (dec.rho <= 1)).all())
            assert bool((dec.rho >= states[b].rho * cfg.lam_dyn - 1e-15).all())  # decays at most by lam_dyn
            new, info = dec.refresh(motion, prio, gens[b], score=score, backend=b, fused=fused)
            if b == "taichi":  # the torch state is then held equal to it below
                _check_invariants(dec, new, info, motion, cfg, step)
            out[b] = (dec, new, info)
        (da, a, ia), (db, b_, ib) = out["taichi"], out["torch"]
        where = f"seed {seed}, step {step}, {cfg}"
        assert torch.equal(ia.keep_idx, ib.keep_idx) and torch.equal(ia.new_voxels, ib.new_voxels), where
        assert torch.allclose(da.rho, db.rho, atol=1e-14, rtol=0), where
        assert torch.equal(da.fov, db.fov), where
        assert torch.allclose(ia.displacement, ib.displacement, atol=1e-13, rtol=0), where
        for name in GaussianState._SLOTS:
            assert torch.allclose(getattr(a, name).double(), getattr(b_, name).double(), atol=1e-13, rtol=0), \
                f"{name}: {where}"
        states = {"taichi": a, "torch": b_}
        refreshes += 1
    return refreshes, int(states["taichi"].age.max())


@pytest.mark.parametrize("block", range(4))
def test_random_refreshes_keep_invariants_and_backends_agree(block):
    total, oldest = 0, 0
    for chain in range(block * CHAINS // 4, (block + 1) * CHAINS // 4):
        n, age = _chain(1000 + 7 * chain)
        total, oldest = total + n, max(oldest, age)
    assert total == STEPS * CHAINS // 4
    assert oldest > 2  # the chains do carry slots across frames, not only resample
