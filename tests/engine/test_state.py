"""engine.state: propagation, FoV, confidence, survivor selection, new-slot sampling, GaussianState."""
import dataclasses
import itertools
import math

import pytest
import torch
from scipy.stats import chi2

import engine
from engine import Cameras, GaussianState, VoxelGrid
from engine.state import (NO_CLASS, POLICIES, StateConfig, confidence_step, dynamic_decay, eligible, in_fov,
                          observation, propagate, propagate_rotations, pruning_region, ranks, sample_new,
                          select_survivors, update_confidence)
from tests.conftest import requires_cuda

F64 = torch.float64


def rig(n, dtype=F64, device="cpu", width=80, height=32):
    """n cameras at the ego origin looking outwards around the z axis (OpenCV axes)."""
    intr = torch.tensor([[40.0, 0, 40], [0, 40, 16], [0, 0, 1]], dtype=dtype).repeat(n, 1, 1)
    w2c = []
    for c in range(n):
        a = 2 * math.pi * c / n
        t = torch.eye(4, dtype=dtype)
        t[:3, :3] = torch.tensor([[math.sin(a), -math.cos(a), 0], [0, 0, -1], [math.cos(a), math.sin(a), 0]], dtype=dtype)
        w2c.append(t)
    return Cameras(intr.to(device), torch.stack(w2c).to(device), width, height)


def yaw_motion(yaw, tx, ty):
    t = torch.eye(4, dtype=F64)
    t[:2, :2] = torch.tensor([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]], dtype=F64)
    t[0, 3], t[1, 3] = tx, ty
    return t


def gen_on(device, seed):
    return torch.Generator(device=device).manual_seed(seed)


# ---------------------------------------------------------------- VoxelGrid.unflat_index

def test_unflat_index_inverts_flat_index():
    grid = VoxelGrid((0.0, 0.0, 0.0), 1.0, (3, 5, 2))
    idx = torch.stack(torch.meshgrid(*(torch.arange(n) for n in grid.shape), indexing="ij"), -1).reshape(-1, 3)
    flat = grid.flat_index(idx)
    assert torch.equal(flat, torch.arange(grid.num_voxels))  # row-major [x, y, z]
    back = grid.unflat_index(flat)
    assert back.dtype == torch.int64 and torch.equal(back, idx)
    # batch dimensions are kept; int32 input is accepted
    assert torch.equal(grid.unflat_index(flat.reshape(5, 6).int()), idx.reshape(5, 6, 3))
    assert grid.unflat_index(torch.tensor(7)).tolist() == [0, 3, 1]
    assert grid.unflat_index(torch.zeros(0, dtype=torch.int64)).shape == (0, 3)


@pytest.mark.parametrize("flat, exc, msg", [
    (torch.tensor([0, 30]), ValueError, r"\[0, 30\)"),
    (torch.tensor([-1]), ValueError, "flat indices"),
    (torch.tensor([1.0]), TypeError, "integer"),
    (torch.tensor([True]), TypeError, "integer"),
    ([1, 2], TypeError, "flat must be a torch.Tensor"),
])
def test_unflat_index_bad_input(flat, exc, msg):
    with pytest.raises(exc, match=msg):
        VoxelGrid((0.0, 0.0, 0.0), 1.0, (3, 5, 2)).unflat_index(flat)


# ---------------------------------------------------------------- propagate / in_fov

def test_propagate_is_rigid_transform_and_differentiable():
    g = torch.Generator().manual_seed(0)
    p = torch.randn(7, 3, dtype=F64, generator=g)
    t = yaw_motion(0.3, 1.5, -2.0)
    t[2, 3] = 0.25
    new, disp = propagate(p, t)
    want = (t @ torch.cat([p, torch.ones(7, 1, dtype=F64)], 1).T).T[:, :3]
    assert torch.allclose(new, want, atol=1e-14) and torch.allclose(disp, want - p, atol=1e-14)
    # distances are preserved by a rigid motion
    assert torch.allclose(torch.cdist(new, new), torch.cdist(p, p), atol=1e-12)
    pr = p.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: propagate(x, t), (pr,))


def _quat_to_matrix(q):
    """Rotation matrix (3, 3) of a unit quaternion (w, x, y, z), float64 (the test's own reference)."""
    w, x, y, z = (float(v) for v in q)
    return torch.tensor([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]], dtype=F64)


def _axis_angle(axis, angle):
    a = torch.tensor(axis, dtype=F64)
    a = a / a.norm()
    k = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=F64)
    return torch.eye(3, dtype=F64) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)  # Rodrigues


@pytest.mark.parametrize("axis, angle", [((0, 0, 1), math.pi / 2), ((0, 0, 1), -0.3), ((1, 2, -0.5), 2.9),
                                         ((1, 0, 0), math.pi), ((0.2, -1, 0.1), 0.0)])
def test_propagate_rotations_left_multiplies_by_ego_rotation(axis, angle):
    g = torch.Generator().manual_seed(1)
    q = torch.randn(9, 4, dtype=F64, generator=g)
    t = torch.eye(4, dtype=F64)
    t[:3, :3] = _axis_angle(axis, angle)
    t[:3, 3] = torch.tensor([3.0, -1.0, 0.5])  # the translation does not rotate anything
    out = propagate_rotations(q, t)
    assert out.shape == (9, 4) and out.dtype == F64
    assert torch.allclose(out.norm(dim=-1), torch.ones(9, dtype=F64), atol=1e-15)
    for a, b in zip(q / q.norm(dim=-1, keepdim=True), out):
        assert torch.allclose(_quat_to_matrix(b), t[:3, :3] @ _quat_to_matrix(a), atol=1e-13, rtol=0)
    # float32 in, float32 out (the math runs in float64)
    assert propagate_rotations(q.float(), t).dtype == torch.float32
    assert torch.autograd.gradcheck(lambda x: propagate_rotations(x, t), (q[:3].clone().requires_grad_(),))


def test_propagate_rotations_90_degree_yaw_by_hand():
    yaw = yaw_motion(math.pi / 2, 0.0, 0.0)
    ident = torch.tensor([[1.0, 0, 0, 0]], dtype=F64)
    c = math.sqrt(0.5)
    assert torch.allclose(propagate_rotations(ident, yaw), torch.tensor([[c, 0, 0, c]], dtype=F64), atol=1e-15)
    # a Gaussian whose long axis pointed along x now points along y
    r = _quat_to_matrix(propagate_rotations(ident, yaw)[0])
    assert torch.allclose(r @ torch.tensor([1.0, 0, 0], dtype=F64), torch.tensor([0.0, 1, 0], dtype=F64), atol=1e-15)
    # four quarter turns come back to the start (up to the quaternion's sign)
    q = torch.tensor([[0.3, -0.2, 0.9, 0.1]], dtype=F64)
    q4 = q
    for _ in range(4):
        q4 = propagate_rotations(q4, yaw)
    assert torch.allclose(q4.abs(), (q / q.norm()).abs(), atol=1e-14)


def test_in_fov_hand_made_boundaries():
    # camera 0 at the origin looking along +z of the world; camera 1 looking along -z
    intr = torch.tensor([[10.0, 0, 5], [0, 10, 5], [0, 0, 1]], dtype=F64).repeat(2, 1, 1)
    flip = torch.diag(torch.tensor([1.0, -1, -1, 1], dtype=F64))
    cams = Cameras(intr, torch.stack([torch.eye(4, dtype=F64), flip]), 10, 10)
    pts = torch.tensor([
        [0.0, 0, 1],      # centre of camera 0
        [-0.5, 0, 1],     # u = 0 exactly: inside (0 <= u)
        [0.5, 0, 1],      # u = W exactly: outside (u < W)
        [0, -0.5, 1],     # v = 0: inside
        [0, 0.5, 1],      # v = H: outside
        [0, 0, -1],       # behind camera 0, centre of camera 1
        [0.6, 0, -1],     # behind camera 0, off camera 1's image (u = 11)
        [0, 0, 0],        # z = 0 in both: outside
    ], dtype=F64)
    want = [True, True, False, True, False, True, False, False]
    for backend in ("taichi", "torch"):
        assert in_fov(pts, cams, backend=backend).tolist() == want
    none = Cameras(torch.zeros(0, 3, 3, dtype=F64), torch.zeros(0, 4, 4, dtype=F64), 10, 10)
    assert not in_fov(pts, none).any() and not in_fov(pts, none, backend="torch").any()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_in_fov_taichi_equals_torch(device, dtype):
    g = gen_on(device, 1)
    pts = (torch.rand(3000, 3, dtype=dtype, generator=g, device=device) - 0.5) * torch.tensor([60.0, 60, 8], dtype=dtype, device=device)
    cams = rig(5, dtype, device)
    a, b = in_fov(pts, cams), in_fov(pts, cams, backend="torch")
    assert 0 < int(b.sum()) < 3000
    assert torch.equal(a, b)


# ---------------------------------------------------------------- confidence

def test_observation_formula():
    opac = torch.tensor([0.5, 0.5, 1.0], dtype=F64)
    means = torch.tensor([[3.0, 4, 0], [3.0, 4, 0], [0, 0, 0]], dtype=F64)
    o = observation(opac, means, torch.tensor([True, False, True]), lam_dist=20.0)
    assert torch.allclose(o, torch.tensor([0.5 / 1.25, 0.0, 1.0], dtype=F64), atol=1e-15)


@pytest.mark.parametrize("lam, o", [(0.8, 0.3), (0.5, 1.0), (1.0, 0.05), (0.2, 0.0)])
def test_confidence_recursion_closed_form(lam, o):
    rho = torch.zeros(3, dtype=F64)
    obs = torch.full((3,), o, dtype=F64)
    for t in range(1, 31):
        rho = update_confidence(rho, obs, lam)
        assert torch.allclose(rho, torch.full((3,), 1 - (1 - lam * o) ** t, dtype=F64), atol=1e-13, rtol=0)


def test_dynamic_decay_only_dynamic_classes():
    rho = torch.tensor([0.5, 0.5, 0.5, 0.5], dtype=F64)
    out = dynamic_decay(rho, torch.tensor([0, 2, 4, NO_CLASS]), [2, 4], lam_dyn=0.9)
    assert out.tolist() == pytest.approx([0.5, 0.45, 0.45, 0.5])
    assert torch.equal(dynamic_decay(rho, torch.tensor([0, 2, 4, 1]), [], 0.9), rho)


def test_eligible_thresholds_and_region_box():
    rho = torch.tensor([0.02, 0.001, 0.001, 0.5, 0.5, 0.5], dtype=F64)
    opac = torch.tensor([0.0, 0.5, 0.001, 0.5, 0.5, 0.5], dtype=F64)
    pos = torch.tensor([[0, 0, 0], [0, 0, 0], [0, 0, 0], [-1, -1, -1], [1, 0, 0], [0.999, 0.999, 0.999]], dtype=F64)
    region = [-1, -1, -1, 1, 1, 1]  # lo <= p < hi; either threshold suffices (the paper's OR)
    assert eligible(rho, opac, pos, region, 0.01, 0.01).tolist() == [True, True, False, True, False, True]
    assert eligible(rho, opac, pos, None, 0.01, 0.01).tolist() == [True, True, False, True, True, True]
    assert eligible(rho, opac, pos, None, 0.0, 0.0).tolist() == [True] * 6
    assert eligible(rho, opac, pos, None, 0.001, 0.0).tolist() == [True] * 6  # alpha >= 0 always holds
    assert eligible(rho, opac, pos, None, 0.03, 1.0).tolist() == [False, False, False, True, True, True]
    assert eligible(rho, opac, pos, None, 1.0, 0.4).tolist() == [False, True, False, True, True, True]
    assert eligible(rho, opac, pos, torch.tensor([[-1.0, -1, -1], [1, 1, 1]]), 0.6, 0.6).tolist() == [False] * 6


def test_pruning_region_is_the_papers_box():
    vp = pruning_region(VoxelGrid.occ3d())
    assert vp.shape == (2, 3) and vp.dtype == F64
    assert torch.allclose(vp, torch.tensor([[-41.0, -41, -2], [41, 41, 6.4]], dtype=F64), atol=1e-12)
    assert torch.allclose(pruning_region([-40, -40, -1, 40, 40, 5.4], 0.0, 0.5),
                          torch.tensor([[-40.0, -40, -1.5], [40, 40, 5.9]], dtype=F64), atol=1e-12)
    # the box is what the region arguments take: a slot 0.5 m outside the grid stays eligible
    pos = torch.tensor([[40.5, 0, 0], [41.5, 0, 0], [0, 0, 6.3], [0, 0, -2.1]], dtype=F64)
    one = torch.ones(4, dtype=F64)
    assert eligible(one, one, pos, vp).tolist() == [True, False, True, False]
    assert eligible(one, one, pos, VoxelGrid.occ3d()).tolist() == [False, False, False, False]
    for bad, msg in (((VoxelGrid.occ3d(), -1.0), "margin_xy"), ((VoxelGrid.occ3d(), 1.0, float("nan")), "margin_z"),
                     (([0, 0, 0, 1, 1],), "six"), (("grid",), "VoxelGrid")):
        with pytest.raises((ValueError, TypeError), match=msg):
            pruning_region(*bad)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_confidence_step_taichi_equals_torch(device, dtype):
    g = gen_on(device, 2)
    k = 2000
    means = (torch.rand(k, 3, dtype=dtype, generator=g, device=device) - 0.5) * torch.tensor([90.0, 90, 8], dtype=dtype, device=device)
    rho = torch.rand(k, dtype=dtype, generator=g, device=device) * 0.05
    opac = torch.rand(k, dtype=dtype, generator=g, device=device)
    classes = torch.randint(-1, 17, (k,), generator=g, device=device)
    kw = dict(cameras=rig(6, dtype, device), dynamic_classes=[2, 3, 4, 10], lam=0.7, lam_dist=15.0, lam_dyn=0.85)
    a = confidence_step(rho, opac, means, classes, **kw)
    b = confidence_step(rho, opac, means, classes, backend="torch", **kw)
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    assert torch.allclose(a[0], b[0], atol=tol, rtol=0) and torch.allclose(a[1], b[1], atol=tol, rtol=0)
    assert torch.equal(a[2], b[2])
    assert 0 < int(a[2].sum()) < k and bool((a[0] > rho).any()) and bool((a[0] < rho).any())


def _one_camera():
    """One camera at the ego origin looking along +x (ego x forward, OpenCV: z forward, x right, y down)."""
    w2c = torch.eye(4, dtype=F64)
    w2c[:3, :3] = torch.tensor([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]], dtype=F64)
    intr = torch.tensor([[[10.0, 0, 10], [0, 10, 10], [0, 0, 1]]], dtype=F64)
    return Cameras(intr, w2c[None], 20, 20)


@pytest.mark.parametrize("backend", ["taichi", "torch"])
def test_with_decoded_confidence_hand_made(backend):
    cfg = StateConfig(num_slots=6, num_new=2)
    state, _ = GaussianState.fresh(torch.ones(GRID.shape, dtype=F64), GRID, torch.Generator().manual_seed(0), cfg,
                                   backend=backend)
    state = GaussianState(GRID, cfg, state.ref_positions, state.means, state.opacities, state.classes,
                          torch.tensor([0.0, 0.5, 0.5, 0.2, 0.2, 0.9], dtype=F64), state.age, state.slot_id,
                          state.next_id)
    means = torch.tensor([[20.0, 0, 0],   # in view, 20 m: counts half
                          [20.0, 0, 0],   # same, rho starts at 0.5
                          [-20.0, 0, 0],  # behind the camera: no observation
                          [5.0, 0, 0],    # in view, 5 m, dynamic class
                          [0.0, 30, 0],   # out of view, dynamic class: only the decay
                          [60.0, 0, 0]],  # in view, 60 m
                         dtype=F64)
    alpha = torch.tensor([1.0, 0.6, 1.0, 0.5, 1.0, 0.8], dtype=F64)
    classes = torch.tensor([0, 1, 0, 7, 7, NO_CLASS])
    new = state.with_decoded(means, alpha, classes, _one_camera(), dynamic_classes=[7], backend=backend)
    obs = [1.0 * 0.5, 0.6 * 0.5, 0.0, 0.5 / 1.25, 0.0, 0.8 / 4.0]
    rho0 = [0.0, 0.5, 0.5, 0.2, 0.2, 0.9]
    want = [r + 0.8 * o * (1 - r) for r, o in zip(rho0, obs)]
    want[3] *= 0.9
    want[4] *= 0.9
    assert new.rho.tolist() == pytest.approx(want, abs=1e-15)
    assert new.fov.tolist() == [True, True, False, True, False, True]
    assert torch.equal(new.means, means) and torch.equal(new.opacities, alpha) and torch.equal(new.classes, classes)
    # ids, ages and anchors are untouched; the next refresh's pruning reads this rho
    assert torch.equal(new.slot_id, state.slot_id) and torch.equal(new.ref_positions, state.ref_positions)
    # decoded tensors are stored detached
    m = means.clone().requires_grad_()
    assert not state.with_decoded(m * 1, alpha, classes, _one_camera(), backend=backend).means.requires_grad


# ---------------------------------------------------------------- selection

def test_ranks_are_stable():
    assert ranks(torch.tensor([0.3, 0.1, 0.3, 0.2])).tolist() == [3, 1, 4, 2]
    assert ranks(torch.tensor([1.0, 1.0, 1.0])).tolist() == [1, 2, 3]


@pytest.mark.parametrize("backend", ["taichi", "torch"])
def test_topk_keeps_largest_hybrid_ranks_ties_by_index(backend, gen):
    rho = torch.tensor([0.1, 0.2, 0.3, 0.4, 0.0], dtype=F64)
    opac = torch.tensor([0.4, 0.3, 0.2, 0.1, 0.0], dtype=F64)  # slot 4 is not eligible
    pos = torch.zeros(5, 3, dtype=F64)
    # ranks among the 4 eligible: rho 1 2 3 4, alpha 4 3 2 1 -> hybrid 4 3 3 4
    keep = select_survivors(rho, opac, pos, None, 3, "topk", gen, backend=backend)
    assert keep.tolist() == [0, 1, 3]
    assert select_survivors(rho, opac, pos, None, 2, "topk", gen, backend=backend).tolist() == [0, 3]
    # at most budget eligible: all of them, in ascending order, whatever the policy
    for policy in POLICIES:
        kw = dict(score=rho) if policy in ("score", "multinomial_acc") else {}
        assert select_survivors(rho, opac, pos, None, 4, policy, gen, backend=backend, **kw).tolist() == [0, 1, 2, 3]
        assert select_survivors(rho, opac, pos, None, 0, policy, gen, backend=backend, **kw).tolist() == []
    # region and thresholds apply before the budget
    pos[0] = torch.tensor([5.0, 0, 0])
    assert select_survivors(rho, opac, pos, [-1, -1, -1, 1, 1, 1], 9, "topk", gen, backend=backend).tolist() == [1, 2, 3]
    # either threshold suffices: slot 0 by alpha 0.4, slot 3 by rho 0.4; slot 4 has neither
    assert select_survivors(rho, opac, pos, None, 9, "topk", gen, tau_rho=0.15, tau_alpha=0.15,
                            backend=backend).tolist() == [0, 1, 2, 3]
    assert select_survivors(rho, opac, pos, None, 9, "topk", gen, tau_rho=0.35, tau_alpha=0.35,
                            backend=backend).tolist() == [0, 3]


def _exact_subset_probs(weights, n):
    """Law of the set drawn by sequential sampling without replacement, probability ∝ weights."""
    probs = {}
    for seq in itertools.permutations(range(len(weights)), n):
        p, rest = 1.0, float(sum(weights))
        for i in seq:
            if rest <= 0:
                p = 0.0
                break
            p *= weights[i] / rest
            rest -= weights[i]
        key = tuple(sorted(seq))
        probs[key] = probs.get(key, 0.0) + p
    return probs


def _chi2_stat(counts, probs, draws):
    return sum((counts.get(s, 0) - draws * p) ** 2 / (draws * p) for s, p in probs.items() if p > 0)


def _subset_counts(draw_fn, draws):
    counts = {}
    for _ in range(draws):
        key = tuple(sorted(draw_fn()))
        counts[key] = counts.get(key, 0) + 1
    return counts


@pytest.mark.parametrize("policy, backend", [("multinomial", "taichi"), ("opacity", "torch"), ("score", "taichi"),
                                             ("multinomial_acc", "taichi"), ("multinomial_acc", "torch")])
def test_survivor_frequencies_match_sequential_sampling(policy, backend):
    # six slots, slot 2 ineligible; ranks among the five eligible (slots 0 1 3 4 5):
    rho = torch.tensor([0.1, 0.2, 0.0, 0.5, 0.4, 0.3], dtype=F64)      # ranks 1 2 5 4 3
    opac = torch.tensor([0.5, 0.1, 0.0, 0.2, 0.3, 0.4], dtype=F64)     # ranks 5 1 2 3 4
    score = torch.tensor([3.0, 1.0, 9.0, 2.0, 5.0, 4.0], dtype=F64)    # ranks 3 1 2 5 4
    slots = [0, 1, 3, 4, 5]
    weights = {"multinomial": [5, 2, 5, 4, 4], "opacity": [5, 1, 2, 3, 4], "score": [3, 1, 2, 5, 4],
               "multinomial_acc": [5, 1, 2, 5, 4]}[policy]  # max(rank(score), rank(alpha))
    probs = {tuple(slots[i] for i in s): p for s, p in _exact_subset_probs(weights, 2).items()}
    assert sum(probs.values()) == pytest.approx(1.0)
    g, draws = torch.Generator().manual_seed(11), 2000
    counts = _subset_counts(lambda: select_survivors(rho, opac, torch.zeros(6, 3, dtype=F64), None, 2, policy, g,
                                                     score=score, backend=backend).tolist(), draws)
    assert all(2 not in s for s in counts)
    limit = chi2.ppf(1 - 1e-4, len(probs) - 1)
    assert _chi2_stat(counts, probs, draws) < limit
    # the test has power: the same counts are far from uniform selection
    uniform = {s: 1 / len(probs) for s in probs}
    assert _chi2_stat(counts, uniform, draws) > limit


def test_select_same_seed_same_result_and_backends_agree(device):
    g = gen_on(device, 3)
    k = 3000
    rho, opac = torch.rand(k, dtype=F64, generator=g, device=device), torch.rand(k, dtype=F64, generator=g, device=device)
    pos = torch.randn(k, 3, dtype=F64, generator=g, device=device) * 30
    out = {}
    for backend in ("taichi", "torch"):
        for policy in POLICIES:
            for seed in (5, 5, 6):
                out[backend, policy, seed] = select_survivors(rho, opac, pos, [-70, -70, -70, 70, 70, 70], 1000, policy,
                                                              gen_on(device, seed), score=rho * opac, backend=backend)
    for policy in POLICIES:
        a = out["taichi", policy, 5]
        assert a.shape == (1000,) and torch.equal(a, torch.unique(a))
        assert torch.equal(a, out["torch", policy, 5])
        assert torch.equal(out["taichi", policy, 6], out["torch", policy, 6])
        assert torch.equal(a, out["taichi", policy, 6]) == (policy == "topk")


# ---------------------------------------------------------------- sample_new

def _sample_counts(priority, n, density=None, beta=0.0, backend="taichi", draws=2000, seed=0):
    g = torch.Generator().manual_seed(seed)
    return _subset_counts(lambda: sample_new(priority, n, g, density, beta, backend).tolist(), draws)


@pytest.mark.parametrize("backend", ["taichi", "torch"])
def test_sample_new_frequencies_match_sequential_sampling(backend):
    prio = torch.tensor([[[0.0, 1.0, 2.0], [3.0, 4.0, 0.5]]], dtype=F64)  # (1, 2, 3)
    probs = _exact_subset_probs(prio.flatten().tolist(), 2)
    counts = _sample_counts(prio, 2, backend=backend)
    assert all(0 not in s for s in counts)  # zero weight never drawn while positives remain
    limit = chi2.ppf(1 - 1e-4, sum(p > 0 for p in probs.values()) - 1)
    assert _chi2_stat(counts, probs, 2000) < limit
    assert _chi2_stat(counts, _exact_subset_probs([1.0] * 6, 2), 2000) > limit
    # with a density volume the weight is priority * exp(-beta * density)
    dens = torch.tensor([[[0.0, 2.0, 0.0], [1.0, 3.0, 0.0]]], dtype=F64)
    w = (prio * torch.exp(-0.7 * dens)).flatten().tolist()
    counts = _sample_counts(prio, 2, dens, 0.7, backend=backend, seed=1)
    assert _chi2_stat(counts, _exact_subset_probs(w, 2), 2000) < limit


def test_sample_new_concentrated_weights_rebuild_path():
    # two heavy voxels take almost all the draws, so the sampler must rebuild its CDF to find the light ones
    w = [1000.0, 1.0, 1000.0, 1.0, 2.0, 1.0]
    prio = torch.tensor(w, dtype=F64).reshape(1, 1, 6)
    probs = _exact_subset_probs(w, 4)
    draws = 2000
    counts = _sample_counts(prio, 4, draws=draws, seed=3)
    # chi-square over the subsets expected at least 5 times, the rare ones pooled into one cell
    common = {s for s, p in probs.items() if p * draws >= 5}
    pooled = {s: p for s, p in probs.items() if s in common}
    pooled["rare"] = 1 - sum(pooled.values())
    merged = {s: c for s, c in counts.items() if s in common}
    merged["rare"] = draws - sum(merged.values())
    assert _chi2_stat(merged, pooled, draws) < chi2.ppf(1 - 1e-4, len(pooled) - 1)
    wrong = _exact_subset_probs([1.0] * 6, 4)
    assert 0.5 * sum(abs(counts.get(s, 0) / draws - p) for s, p in wrong.items()) > 0.2


@pytest.mark.parametrize("backend", ["taichi", "torch"])
def test_sample_new_fewer_positive_than_n_is_uniform_rest(backend):
    prio = torch.zeros(1, 2, 3, dtype=F64)
    prio[0, 1, 1] = 0.3  # flat index 4 is the only positive voxel
    counts = _sample_counts(prio, 3, backend=backend, draws=1000)
    assert all(4 in s for s in counts)
    rest = {tuple(sorted(c + (4,))): 1 / 10 for c in itertools.combinations([0, 1, 2, 3, 5], 2)}
    assert _chi2_stat(counts, rest, 1000) < chi2.ppf(1 - 1e-4, 9)
    # all-zero priority: a uniform draw; n = grid size: a permutation
    out = sample_new(torch.zeros(2, 2, 2, dtype=F64), 8, torch.Generator().manual_seed(0), backend=backend)
    assert sorted(out.tolist()) == list(range(8))
    assert sample_new(prio, 0, torch.Generator(), backend=backend).shape == (0,)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_sample_new_taichi_equals_torch_and_reproducible(device, dtype):
    g = gen_on(device, 4)
    prio = torch.rand(20, 20, 8, dtype=dtype, generator=g, device=device) ** 4
    prio[prio < 0.05] = 0  # about 40 % zeros
    dens = torch.rand(20, 20, 8, dtype=dtype, generator=g, device=device)
    for kw in (dict(), dict(density=dens, beta=1.5)):
        a = sample_new(prio, 700, gen_on(device, 9), **kw)
        assert torch.equal(a, sample_new(prio, 700, gen_on(device, 9), backend="torch", **kw))
        assert torch.equal(a, sample_new(prio, 700, gen_on(device, 9), **kw))
        assert not torch.equal(a, sample_new(prio, 700, gen_on(device, 10), **kw))
        assert a.unique().numel() == 700 and int(a.min()) >= 0 and int(a.max()) < prio.numel()
    # more than the positive voxels: every positive one is in, nothing repeats
    npos = int((prio > 0).sum())
    b = sample_new(prio, npos + 50, gen_on(device, 9))
    assert torch.equal(b, sample_new(prio, npos + 50, gen_on(device, 9), backend="torch"))
    assert b.unique().numel() == npos + 50 and bool((prio.flatten()[b[:npos]] > 0).all())


def test_sample_new_cuda_shaped_kernels_on_the_cpu():
    # CUDA's variant (parallel searches, block prefix by torch.cumsum) runs on the CPU as well
    from engine.state.sampling import _sample_taichi

    g = torch.Generator().manual_seed(4)
    prio = torch.rand(20, 20, 8, dtype=F64, generator=g) ** 4
    prio[prio < 0.05] = 0
    dens = torch.rand(20, 20, 8, dtype=F64, generator=g)
    flat, d = prio.reshape(-1), dens.reshape(-1)
    for n, use_dens in ((700, False), (700, True), (int((prio > 0).sum()) + 50, False)):
        want = sample_new(prio, n, gen_on("cpu", 9), dens if use_dens else None, 1.5 if use_dens else 0.0,
                          backend="torch")
        got = _sample_taichi(flat, d if use_dens else flat, use_dens, 1.5, n, gen_on("cpu", 9), cpu=False)
        assert torch.equal(got, want)


# ---------------------------------------------------------------- GaussianState

GRID = VoxelGrid((-4.0, -4.0, -1.0), 0.5, (16, 16, 4))
DYN = [2, 3, 4]


def _decode(state, g, device, spread=0.3):
    """A stand-in decoder: centres near the anchors, random opacities and classes."""
    k, dtype = len(state), state.dtype
    return (state.ref_positions + spread * torch.randn(k, 3, generator=g, device=device, dtype=dtype),
            torch.rand(k, generator=g, device=device, dtype=dtype) ** 2,
            torch.randint(-1, 17, (k,), generator=g, device=device))


def _run_refreshes(steps, backend, seed, cfg, device="cpu", check=True, dtype=torch.float32, fused=True):
    g = gen_on(device, seed)
    cams = rig(3, dtype, device)
    prio = torch.rand(GRID.shape, generator=g, device=device, dtype=dtype)
    state, info = GaussianState.fresh(prio, GRID, g, cfg, backend=backend)
    k = cfg.num_slots
    assert info.new_voxels.shape == (k,) and info.keep_idx.numel() == 0 and info.displacement.shape == (0, 3)
    for step in range(steps):
        prio = torch.rand(GRID.shape, generator=g, device=device, dtype=dtype) * \
            (torch.rand(GRID.shape, generator=g, device=device, dtype=dtype) > 0.3)
        state = state.with_decoded(*_decode(state, g, device), cams, DYN, backend=backend)
        motion = yaw_motion(0.2 * (float(torch.rand(1, generator=g, device=device)) - 0.5),
                            float(torch.rand(1, generator=g, device=device)), 0.1)
        score = torch.rand(k, generator=g, device=device, dtype=dtype)
        new, info = state.refresh(motion, prio, g, score=score, backend=backend, fused=fused)
        if check:
            _check_refresh(state, new, info, motion, cfg)
        state = new
    return state


def _check_refresh(old, new, info, motion, cfg):
    k, keep, vox = cfg.num_slots, info.keep_idx, info.new_voxels
    s, m = keep.shape[0], vox.shape[0]
    assert len(new) == k and s + m == k and m >= cfg.num_new
    for name in GaussianState._SLOTS:
        t = getattr(new, name)
        assert t.shape[0] == k
        assert not t.is_floating_point() or bool(torch.isfinite(t).all()), name
    assert torch.equal(keep, torch.unique(keep)) and vox.unique().numel() == m
    # EMC: survivors sit at T applied to the DECODED centre, and the displacement is per old slot
    p, disp = propagate(old.means, motion)
    elig = eligible(old.rho, old.opacities, p, pruning_region(GRID), cfg.tau_rho, cfg.tau_alpha)
    assert bool(elig[keep].all())
    if int(elig.sum()) <= k - cfg.num_new:
        assert torch.equal(keep, torch.nonzero(elig).flatten())
    assert torch.allclose(new.ref_positions[:s], p[keep], atol=1e-5) and torch.equal(new.means[:s], new.ref_positions[:s])
    assert torch.allclose(info.displacement, disp, atol=1e-5) and info.displacement.shape == (k, 3)
    # survivors keep id, confidence (no update in refresh), opacity and class, and grow one frame older
    assert torch.equal(new.slot_id[:s], old.slot_id[keep]) and torch.equal(new.age[:s], old.age[keep] + 1)
    assert torch.equal(new.rho[:s], old.rho[keep]) and torch.equal(new.opacities[:s], old.opacities[keep])
    assert torch.equal(new.classes[:s], old.classes[keep])
    # new slots: rho 0, age 0, fresh ids, at the centres of their voxels
    assert bool((new.rho[s:] == 0).all()) and bool((new.age[s:] == 0).all())
    assert bool((new.classes[s:] == NO_CLASS).all()) and bool((new.opacities[s:] == 0).all())
    assert torch.equal(new.slot_id[s:], torch.arange(old.next_id, old.next_id + m, device=keep.device))
    assert torch.allclose(new.ref_positions[s:], GRID.index_to_world(GRID.unflat_index(vox), new.dtype), atol=1e-6)
    assert torch.equal(new.means[s:], new.ref_positions[s:])
    assert new.slot_id.unique().numel() == k and new.next_id == old.next_id + m


def test_refresh_invariants_over_many_steps(device):
    cfg = StateConfig(num_slots=48, num_new=12, tau_rho=0.02, tau_alpha=0.02)
    state = _run_refreshes(100, "taichi", 21, cfg, device)
    assert int(state.age.max()) > 3  # some slots do survive many frames
    _run_refreshes(20, "torch", 22, dataclasses.replace(cfg, policy="multinomial_acc"), device)
    _run_refreshes(20, "taichi", 23, dataclasses.replace(cfg, policy="opacity"), device, fused=False)


def test_refresh_backends_agree_and_seed_reproduces(device):
    for cfg in (StateConfig(num_slots=40, num_new=10), StateConfig(num_slots=40, num_new=10, policy="topk"),
                StateConfig(num_slots=40, num_new=10, policy="multinomial_acc")):
        for dtype in (torch.float64, torch.float32) if cfg.policy == "multinomial" else (torch.float64,):
            a = _run_refreshes(8, "taichi", 5, cfg, device, check=False, dtype=dtype)
            b = _run_refreshes(8, "torch", 5, cfg, device, check=False, dtype=dtype)
            c = _run_refreshes(8, "taichi", 5, cfg, device, check=False, dtype=dtype)
            # the composed Taichi kernels (CUDA's path) against the fused CPU kernel
            e = _run_refreshes(8, "taichi", 5, cfg, device, check=False, dtype=dtype, fused=False)
            for name in GaussianState._SLOTS:
                tol = 1e-12 if dtype == torch.float64 else 1e-5
                assert torch.allclose(getattr(a, name).double(), getattr(b, name).double(), atol=tol, rtol=0), name
                assert torch.allclose(getattr(e, name).double(), getattr(b, name).double(), atol=tol, rtol=0), name
                assert torch.equal(getattr(a, name), getattr(c, name)), name
            assert int(a.age.max()) > 0
    d = _run_refreshes(8, "taichi", 6, cfg, device, check=False, dtype=torch.float64)
    assert not torch.equal(a.ref_positions, d.ref_positions)


def _decoded_state(k, m, device, backend, seed=0):
    """A float64 state whose K slots were all decoded inside the grid with high alpha (all eligible)."""
    cfg = StateConfig(num_slots=k, num_new=m)
    g = gen_on(device, seed)
    state, _ = GaussianState.fresh(torch.rand(GRID.shape, dtype=F64, generator=g, device=device), GRID, g, cfg,
                                   backend=backend)
    means = state.ref_positions + 0.2 * torch.randn(k, 3, dtype=F64, generator=g, device=device)
    alpha = 0.5 + 0.5 * torch.rand(k, dtype=F64, generator=g, device=device)
    return state.with_decoded(means, alpha, torch.zeros(k, dtype=torch.int64, device=device), rig(6, F64, device),
                              backend=backend), g


@pytest.mark.parametrize("backend", ["taichi", "torch"])
def test_static_world_keeps_carried_centres_exactly(device, backend):
    state, g = _decoded_state(30, 10, device, backend)
    prio = torch.rand(GRID.shape, dtype=F64, generator=g, device=device)
    new, info = state.refresh(torch.eye(4, dtype=F64), prio, g, region=None, backend=backend)
    s = info.keep_idx.numel()
    assert s == 20
    assert torch.equal(new.means[:s], state.means[info.keep_idx])  # exactly, not approximately
    assert torch.equal(new.ref_positions[:s], state.means[info.keep_idx])
    assert bool((info.displacement == 0).all())


def _numpy_rigid(points, motion):
    import numpy as np

    p = points.detach().cpu().numpy().astype(np.float64)
    t = motion.numpy()
    return torch.from_numpy(p @ t[:3, :3].T + t[:3, 3])


@pytest.mark.parametrize("backend", ["taichi", "torch"])
@pytest.mark.parametrize("motion", ["translation", "rotation", "both"])
def test_rigid_motion_moves_carried_centres_exactly_by_t(device, backend, motion):
    t = {"translation": yaw_motion(0.0, 1.25, -0.5), "rotation": yaw_motion(math.pi / 2, 0.0, 0.0),
         "both": yaw_motion(0.37, 2.0, 0.3)}[motion]
    if motion == "both":
        t[:3, :3] = t[:3, :3] @ _axis_angle((1, 0, 0), 0.05)
        t[2, 3] = 0.1
    state, g = _decoded_state(30, 10, device, backend, seed=3)
    new, info = state.refresh(t, torch.rand(GRID.shape, dtype=F64, generator=g, device=device), g, region=None,
                              backend=backend)
    s, keep = info.keep_idx.numel(), info.keep_idx
    want = _numpy_rigid(state.means, t)
    assert torch.allclose(new.means[:s].cpu(), want[keep.cpu()], atol=1e-13, rtol=0)
    assert torch.allclose(info.displacement.cpu(), want - state.means.cpu(), atol=1e-13, rtol=0)
    if motion == "translation":
        assert torch.allclose(info.displacement.cpu(), t[:3, 3].expand(30, 3), atol=1e-14, rtol=0)
    if motion == "rotation":  # a quarter turn left: (x, y) -> (-y, x)
        m = state.means[keep]
        assert torch.allclose(new.means[:s], torch.stack([-m[:, 1], m[:, 0], m[:, 2]], -1), atol=1e-13, rtol=0)


@pytest.mark.parametrize("backend", ["taichi", "torch"])
def test_refresh_prunes_by_thresholds_and_region(device, backend):
    cfg = StateConfig(num_slots=8, num_new=1, tau_rho=0.1, tau_alpha=0.2)  # budget 7: nothing sampled away
    g = gen_on(device, 0)
    state, _ = GaussianState.fresh(torch.ones(GRID.shape, dtype=F64, device=device), GRID, g, cfg, backend=backend)
    # GRID spans [-4, 4] x [-4, 4] x [-1, 1]; its pruning box V_p [-5, 5] x [-5, 5] x [-2, 2]
    means = torch.tensor([[0.0, 0, 0], [4.5, 0, 0], [0, 0, 1.5], [5.5, 0, 0], [0, 0, -2.5],
                          [1.0, 1, 0], [1.0, 1, 0], [-3.9, 4.9, 1.9]], dtype=F64, device=device)
    # 5: low rho, visible now (kept); 6: faint now, seen well before (kept); 7: both below
    rho = torch.tensor([0.5, 0.5, 0.5, 0.5, 0.5, 0.05, 0.5, 0.09], dtype=F64, device=device)
    alpha = torch.tensor([0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.1, 0.19], dtype=F64, device=device)
    state = GaussianState(GRID, cfg, means, means, alpha, state.classes, rho, state.age, state.slot_id, state.next_id)
    prio = torch.ones(GRID.shape, dtype=F64, device=device)
    new, info = state.refresh(torch.eye(4, dtype=F64), prio, g, backend=backend)
    assert info.keep_idx.tolist() == [0, 1, 2, 5, 6]  # 3, 4 leave V_p; 7 below both thresholds
    assert info.new_voxels.numel() == 3
    assert state.refresh(torch.eye(4, dtype=F64), prio, g, region="grid",
                         backend=backend)[1].keep_idx.tolist() == [0, 5, 6]
    assert state.refresh(torch.eye(4, dtype=F64), prio, g, region=None, backend=backend)[1].keep_idx.tolist() == \
        [0, 1, 2, 3, 4, 5, 6]
    # the ego moves 1 m forward: everything moves 1 m back, slot 1 (4.5 -> 3.5) now inside the grid too
    assert state.refresh(yaw_motion(0.0, -1.0, 0.0), prio, g, region="grid",
                         backend=backend)[1].keep_idx.tolist() == [0, 1, 5, 6]
    wide = dataclasses.replace(cfg, margin_xy=2.0, margin_z=1.2)  # slot 3 comes in, slot 4 (z = -2.5) stays out
    state = GaussianState(GRID, wide, means, means, alpha, state.classes, rho, state.age, state.slot_id, state.next_id)
    assert state.refresh(torch.eye(4, dtype=F64), prio, g, backend=backend)[1].keep_idx.tolist() == [0, 1, 2, 3, 5, 6]


# ---------------------------------------------------------------- the paper's eligibility rule, every path
# K' = {k | (rho_k >= tau_rho OR alpha_k >= tau_alpha) and p_k in V_p}, tau_rho = tau_alpha = 0.01.

ELIGIBILITY_CASES = {  # name: (rho, alpha, centre, eligible)
    "seen_well_before_faint_now": (0.5, 0.001, (1.0, 1.0, 0.0), True),    # occluded: the memory SGE keeps
    "new_and_visible_now": (0.0, 0.9, (-2.0, 0.5, 0.5), True),
    "both_below": (0.005, 0.005, (0.5, -1.0, 0.0), False),
    "outside_pruning_region": (0.5, 0.9, (5.5, 0.0, 0.0), False),          # V_p of GRID is [-5, 5) in x
    "outside_pruning_region_seen_well": (0.5, 0.001, (0.0, 0.0, -2.5), False),
    "at_the_thresholds": (0.01, 0.0, (0.0, 3.0, 0.0), True),               # >= on each side
}
ELIGIBILITY_PATHS = ["eligible", "select_torch", "select_taichi", "emc_torch", "emc_taichi", "refresh_torch",
                     "refresh_taichi_fused", "refresh_taichi_composed"]


def _eligible_by_path(path, rho, alpha, means, device):
    """bool (K,) eligibility of slots at decoded centres ``means`` (K, 3) as the named path computes it
    (identity ego motion, the default pruning region V_p and the paper's thresholds 0.01)."""
    k = rho.shape[0]
    cfg = StateConfig(num_slots=k, num_new=0)  # budget K: every eligible slot survives, so keep_idx = eligible
    box = pruning_region(GRID, cfg.margin_xy, cfg.margin_z)
    g = gen_on(device, 0)
    if path == "eligible":
        return eligible(rho, alpha, means, box, cfg.tau_rho, cfg.tau_alpha)
    if path.startswith("select_"):
        keep = select_survivors(rho, alpha, means, box, k, "multinomial", g, cfg.tau_rho, cfg.tau_alpha,
                                backend=path.split("_")[1])
    else:
        ids = torch.arange(k, device=device)
        state = GaussianState(GRID, cfg, means, means, alpha, torch.zeros(k, dtype=torch.int64, device=device), rho,
                              torch.zeros_like(ids), ids, k)
        eye = torch.eye(4, dtype=F64)
        if path.startswith("emc_"):
            return state._emc(eye, box, backend=path.split("_")[1])[2]
        backend = path.split("_")[1]
        keep = state.refresh(eye, torch.ones(GRID.shape, dtype=rho.dtype, device=device), g, backend=backend,
                             fused=path.endswith("fused"))[1].keep_idx
    mask = torch.zeros(k, dtype=torch.bool, device=device)
    mask[keep] = True
    return mask


@pytest.mark.parametrize("path", ELIGIBILITY_PATHS)
@pytest.mark.parametrize("case", list(ELIGIBILITY_CASES))
def test_eligibility_is_the_papers_or_rule(case, path, device):
    rho, alpha, centre, want = ELIGIBILITY_CASES[case]
    # the case's slot beside a plainly eligible one, so a path that dropped or kept everything fails too
    t = dict(dtype=F64, device=device)
    got = _eligible_by_path(path, torch.tensor([rho, 0.5], **t), torch.tensor([alpha, 0.5], **t),
                            torch.tensor([centre, (0.0, 0.0, 0.0)], **t), device)
    assert got.tolist() == [want, True], f"{case} via {path}"


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_eligibility_paths_agree_on_random_states(device, dtype):
    g = torch.Generator().manual_seed(11)
    for trial in range(6):
        k = 200
        # values on both sides of 0.01, some exactly at it, and zeros as a new slot has
        rho = torch.rand(k, generator=g, dtype=F64) * 0.03
        alpha = torch.rand(k, generator=g, dtype=F64) * 0.03
        rho[torch.rand(k, generator=g) < 0.1], alpha[torch.rand(k, generator=g) < 0.1] = 0.01, 0.01
        rho[torch.rand(k, generator=g) < 0.2], alpha[torch.rand(k, generator=g) < 0.2] = 0.0, 0.0
        means = (torch.rand(k, 3, generator=g, dtype=F64) - 0.5) * torch.tensor([12.0, 12.0, 5.0], dtype=F64)
        rho, alpha, means = (x.to(device=device, dtype=dtype) for x in (rho, alpha, means))
        masks = {p: _eligible_by_path(p, rho, alpha, means, device) for p in ELIGIBILITY_PATHS}
        ref = masks["eligible"]
        # the OR rule written out here once more, independently of the engine
        box = pruning_region(GRID).to(device=device, dtype=dtype)
        inside = ((means >= box[0]) & (means < box[1])).all(-1)
        assert torch.equal(ref, ((rho >= 0.01) | (alpha >= 0.01)) & inside)
        assert 0 < int(ref.sum()) < k and bool((ref & ((rho < 0.01) | (alpha < 0.01))).any())
        for p, m in masks.items():
            assert torch.equal(m, ref), f"{p}, trial {trial}"


def test_refresh_gather_indexes_model_features():
    cfg = StateConfig(num_slots=20, num_new=5)
    g = torch.Generator().manual_seed(0)
    prio = torch.rand(GRID.shape, generator=g)
    state, info = GaussianState.fresh(prio, GRID, g, cfg)
    feats = torch.randn(20, 4, requires_grad=True)
    state = state.with_decoded(state.ref_positions, torch.full((20,), 0.5), torch.zeros(20, dtype=torch.int64),
                               rig(3, torch.float32))
    new, info = state.refresh(torch.eye(4, dtype=F64), prio, g)
    assert info.keep_idx.numel() > 0
    fresh = torch.zeros(info.new_voxels.shape[0], 4)
    out = info.gather(feats, fresh)
    assert out.shape == (20, 4) and torch.equal(out[: info.keep_idx.numel()], feats[info.keep_idx])
    out.sum().backward()
    assert feats.grad[info.keep_idx].eq(1).all() and int(feats.grad.sum()) == 4 * info.keep_idx.numel()
    with pytest.raises(ValueError, match="new"):
        info.gather(feats, torch.zeros(info.new_voxels.shape[0] + 1, 4))


def test_state_config_validates_each_field():
    for kw, name in ((dict(num_slots=4, num_new=5), "num_new"), (dict(num_slots=0, num_new=0), "num_slots"),
                     (dict(num_slots=8.0), "num_slots"), (dict(num_new=True), "num_new"),
                     (dict(policy="random"), "policy"), (dict(lam=1.5), "lam"), (dict(lam_dist=0.0), "lam_dist"),
                     (dict(lam_dyn=-0.1), "lam_dyn"), (dict(tau_rho=float("nan")), "tau_rho"),
                     (dict(tau_alpha="0.1"), "tau_alpha"), (dict(beta=float("inf")), "beta"),
                     (dict(margin_xy=-1.0), "margin_xy"), (dict(margin_z=None), "margin_z")):
        with pytest.raises((ValueError, TypeError), match=f"StateConfig.{name}"):
            StateConfig(**kw)
    with pytest.raises(ValueError, match="K < M"):
        StateConfig(num_slots=4, num_new=5)


# ---------------------------------------------------------------- bad input

def _bad_cases():
    p, r = torch.zeros(4, 3, dtype=F64), torch.full((4,), 0.5, dtype=F64)
    g = torch.Generator()
    nan_motion = torch.eye(4, dtype=F64)
    nan_motion[0, 3] = float("nan")
    cams = rig(2)
    prio = torch.ones(2, 2, 2, dtype=F64)
    neg = prio.clone()
    neg[0, 0, 0] = -1
    nanp = prio.clone()
    nanp[1, 1, 1] = float("nan")
    state, _ = GaussianState.fresh(torch.ones(GRID.shape), GRID, torch.Generator(), StateConfig(8, 2))
    acc_state, _ = GaussianState.fresh(torch.ones(GRID.shape), GRID, torch.Generator(),
                                       StateConfig(8, 2, policy="multinomial_acc"))
    return [
        (lambda: propagate(torch.zeros(4, 2), torch.eye(4)), "positions"),
        (lambda: propagate(p, nan_motion), "ego_motion"),
        (lambda: propagate(p, torch.ones(4, 4, dtype=F64)), "ego_motion"),
        (lambda: in_fov(p, "cams"), "cameras"),
        (lambda: in_fov(p, cams, backend="cuda"), "backend"),
        (lambda: update_confidence(r, r, lam=1.5), "lam"),
        (lambda: observation(r, p, torch.ones(4, dtype=torch.bool), lam_dist=0), "lam_dist"),
        (lambda: dynamic_decay(r, torch.zeros(4), [1]), "classes"),
        (lambda: confidence_step(r * 3, r, p, torch.zeros(4, dtype=torch.int64), cams), "rho"),
        (lambda: confidence_step(r, r, p, torch.zeros(4, dtype=torch.int64), cams, lam_dist=-1), "lam_dist"),
        (lambda: propagate_rotations(torch.ones(4, 3, dtype=F64), torch.eye(4, dtype=F64)), "quats"),
        (lambda: propagate_rotations(torch.zeros(4, 4, dtype=F64), torch.eye(4, dtype=F64)), "quats"),
        (lambda: propagate_rotations(torch.ones(4, 4, dtype=F64), 2 * torch.eye(4, dtype=F64)), "ego_motion"),
        (lambda: propagate_rotations(torch.ones(4, 4, dtype=F64), nan_motion), "ego_motion"),
        (lambda: select_survivors(r, r, p, None, 2, "best", g), "policy"),
        (lambda: select_survivors(r, r, p, None, 2, "score", g), "score"),
        (lambda: select_survivors(r, r, p, None, -1, "topk", g), "budget"),
        (lambda: select_survivors(r, r, p, None, 2, "topk", 3), "generator"),
        (lambda: select_survivors(r, r, p, [0, 0, 0, 1, -1, 1], 2, "topk", g), "region"),
        (lambda: select_survivors(r, r[:3], p, None, 2, "topk", g), "opacities"),
        (lambda: sample_new(prio, 9, g), "n"),
        (lambda: sample_new(neg, 2, g), "priority"),
        (lambda: sample_new(nanp, 2, g, backend="torch"), "priority"),
        (lambda: sample_new(nanp, 2, g), "priority"),
        (lambda: sample_new(nanp.float(), 2, g), "priority"),
        (lambda: sample_new(neg.float().abs() / 0.0, 2, g), "priority"),  # +inf, float32 bit test
        (lambda: sample_new(prio, 2, g, density=torch.ones(2, 2, dtype=F64)), "density"),
        (lambda: sample_new(prio, 2, g, beta=float("inf")), "beta"),
        (lambda: sample_new(prio[0], 2, g), "priority"),
        (lambda: select_survivors(r, r, p, None, 2, "multinomial_acc", g), "score"),
        (lambda: StateConfig(num_slots=4, num_new=5), "num_new"),
        (lambda: StateConfig(policy="random"), "policy"),
        (lambda: state.refresh(torch.eye(4), torch.ones(3, 3, 3), g), "priority"),
        (lambda: state.refresh(torch.eye(4), torch.ones(GRID.shape, dtype=F64), g), "priority"),
        (lambda: state.refresh(torch.eye(4)[:3], torch.ones(GRID.shape), g), "ego_motion"),
        (lambda: state.refresh(torch.eye(4), torch.ones(GRID.shape), g, backend="torch", region="box"), "region"),
        (lambda: state.refresh(torch.eye(4), torch.ones(GRID.shape), g, region=[1, 2, 3]), "region"),
        (lambda: state.refresh(torch.eye(4), torch.ones(GRID.shape), 7), "generator"),
        (lambda: acc_state.refresh(torch.eye(4), torch.ones(GRID.shape), g), "score"),
        (lambda: acc_state.refresh(torch.eye(4), torch.ones(GRID.shape), g, score=torch.ones(3)), "score"),
        (lambda: state.with_decoded(state.means, state.opacities + 2, state.classes, cams.to(torch.float32)),
         "opacities"),
        (lambda: state.with_decoded(state.means[:3], state.opacities, state.classes, cams.to(torch.float32)), "means"),
        (lambda: state.with_decoded(state.means, state.opacities, state.classes.float(), cams.to(torch.float32)),
         "classes"),
        (lambda: state.with_decoded(state.means, state.opacities, state.classes, "cams"), "cameras"),
    ]


@pytest.mark.parametrize("case", range(len(_bad_cases())))
def test_bad_input_names_the_argument(case):
    fn, name = _bad_cases()[case]
    with pytest.raises((ValueError, TypeError, engine.BackendUnavailableError), match=name):
        fn()


# ---------------------------------------------------------------- CUDA

@requires_cuda
def test_cuda_torch_backend_matches_cpu():
    g = torch.Generator().manual_seed(0)
    k = 500
    means = (torch.rand(k, 3, dtype=F64, generator=g) - 0.5) * 60
    rho, opac = torch.rand(k, dtype=F64, generator=g), torch.rand(k, dtype=F64, generator=g)
    classes = torch.randint(-1, 17, (k,), generator=g)
    cpu = confidence_step(rho, opac, means, classes, rig(4), [2, 3], backend="torch")
    gpu = confidence_step(rho.cuda(), opac.cuda(), means.cuda(), classes.cuda(), rig(4, device="cuda"), [2, 3], backend="torch")
    for a, b in zip(cpu, gpu):
        assert torch.allclose(a.double(), b.cpu().double(), atol=1e-12)
    motion = yaw_motion(0.1, 1.0, 2.0)
    assert torch.allclose(propagate(means, motion)[0], propagate(means.cuda(), motion)[0].cpu(), atol=1e-12)


@requires_cuda
def test_cuda_sampling_reproducible_on_device():
    prio = torch.rand(16, 16, 4, device="cuda", dtype=F64)
    a = sample_new(prio, 100, gen_on("cuda", 1), backend="torch")
    assert torch.equal(a, sample_new(prio, 100, gen_on("cuda", 1), backend="torch")) and a.unique().numel() == 100
    r = torch.rand(300, device="cuda", dtype=F64)
    s = select_survivors(r, r.flip(0), torch.zeros(300, 3, device="cuda", dtype=F64), None, 100, "multinomial",
                         gen_on("cuda", 2), backend="torch")
    assert torch.equal(s, select_survivors(r, r.flip(0), torch.zeros(300, 3, device="cuda", dtype=F64), None, 100,
                                           "multinomial", gen_on("cuda", 2), backend="torch"))


# ---------------------------------------------------------------- the dynamic classes the model passes in

def test_dynamic_class_tables():
    # what the streaming encoder hands to with_decoded(dynamic_classes=...): every road user that moves
    from sgetaichi.classes import OCC3D_NUSCENES, OCC3D_WAYMO

    nusc = {OCC3D_NUSCENES.names[i] for i in OCC3D_NUSCENES.dynamic_classes}
    assert nusc == {"car", "truck", "bus", "trailer", "construction_vehicle", "motorcycle", "bicycle", "pedestrian"}
    waymo = {OCC3D_WAYMO.names[i] for i in OCC3D_WAYMO.dynamic_classes}
    assert waymo == {"vehicle", "pedestrian", "cyclist", "bicycle", "motorcycle"}
