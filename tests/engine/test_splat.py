"""engine.splat: the Taichi backend against the torch reference, gradients, edge cases, errors."""
import math

import pytest
import torch

import engine
from engine import GaussianField, VoxelGrid
from engine.geometry import random_rotations
from engine.splat import splat
from tests.conftest import DEVICE, requires_cuda

MODES = ("probabilistic", "sum")
# Every test runs on the engine's device (SGETAICHI_TEST_ARCH=cuda: the GPU).
F64 = dict(dtype=torch.float64, device=DEVICE)
GRID = VoxelGrid((-1.0, -2.0, 0.5), 0.5, (7, 6, 5))


def random_field(gen, k=24, c=3, dtype=torch.float64, grid=GRID, margin=1.5, device=DEVICE):
    """Anisotropic Gaussians, some straddling the border and some wholly outside."""
    lo = torch.tensor(grid.origin, dtype=dtype) - margin
    hi = torch.tensor(grid.upper, dtype=dtype) + margin
    means = lo + (hi - lo) * torch.rand(k, 3, generator=gen, dtype=dtype)
    scales = torch.exp(math.log(0.1) + math.log(8.0) * torch.rand(k, 3, generator=gen, dtype=dtype))
    rot = random_rotations(k, gen, dtype) * (0.5 + torch.rand(k, 1, generator=gen, dtype=dtype))
    op = 0.05 + 0.9 * torch.rand(k, generator=gen, dtype=dtype)
    feats = torch.randn(k, c, generator=gen, dtype=dtype)
    return [t.to(device) for t in (means, scales, rot, op, feats)]


@pytest.mark.parametrize("mode", MODES)
def test_forward_matches_torch_reference_float64(mode, gen):
    means, scales, rot, op, feats = random_field(gen)
    op[:3] = 0.0  # skipped Gaussians
    means[3] = torch.tensor([-30.0, 40.0, 2.0], **F64)  # far outside: reaches the border voxel
    field = GaussianField(means, scales, rot, op, feats)
    f_ti, o_ti = splat(field, GRID, mode=mode)
    f_ref, o_ref = splat(field, GRID, mode=mode, backend="torch")
    assert f_ti.shape == (7, 6, 5, 3) and o_ti.shape == (7, 6, 5)
    assert f_ti.dtype == torch.float64
    assert o_ref.abs().max() > 0.1  # the field reaches the grid
    torch.testing.assert_close(f_ti, f_ref, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(o_ti, o_ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("mode", MODES)
def test_forward_matches_the_issue_formulas_written_out(mode, gen):
    """An independent dense evaluation of the specification (the torch reference shares the
    reach cubes, precisions and weights of ``_prepare`` with the Taichi backend; this shares
    nothing): every (Gaussian, voxel) of the grid, masked to the cube of the spec."""
    means, scales, rot, op, feats = random_field(gen, k=9, c=2)
    op[0] = 0.0
    field = GaussianField(means, scales, rot, op, feats)
    x = GRID.centers(torch.float64, DEVICE).reshape(-1, 3)  # (V, 3)
    cov = field.covariances()  # R S S^T R^T
    d = x[None] - means[:, None]  # (K, V, 3)
    e = torch.exp(-0.5 * torch.einsum("kvi,kij,kvj->kv", d, torch.linalg.inv(cov), d))
    origin, size, shape = torch.tensor(GRID.origin, **F64), GRID.voxel_size, torch.tensor(GRID.shape, device=DEVICE)
    centre = torch.minimum(torch.floor((means - origin) / size).clamp(min=0), shape - 1)
    radius = torch.ceil(scales.max(1).values * 3.0 / size).clamp(min=1)
    index = torch.floor((x - origin) / size)  # (V, 3)
    inside = ((index[None] - centre[:, None]).abs() <= radius[:, None, None]).all(2) & (op[:, None] != 0)
    e = torch.where(inside, e, torch.zeros_like(e))
    if mode == "sum":
        occ = (op[:, None] * e).sum(0)
        want = (op[:, None, None] * e[:, :, None] * feats[:, None]).sum(0)
    else:
        occ = 1.0 - torch.prod(1.0 - e, 0)
        p = op[:, None] * (2 * math.pi) ** -1.5 / torch.linalg.det(cov).sqrt()[:, None] * e
        total = p.sum(0)
        want = occ[:, None] * (p[:, :, None] * feats[:, None]).sum(0) / total.clamp_min(1e-300)[:, None]
        want = torch.where((total > 1e-9)[:, None], want, torch.zeros_like(want))
    f_ti, o_ti = splat(field, GRID, mode=mode)
    assert occ.max() > 0.1
    torch.testing.assert_close(o_ti.reshape(-1), occ, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(f_ti.reshape(-1, 2), want, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("c", [1, 512])
def test_float32_and_channel_extremes(c, gen):
    params = [t.float() for t in random_field(gen, k=16, c=c)]
    field = GaussianField(*params)
    for mode in MODES:
        f_ti, o_ti = field.splat(GRID, mode=mode, scale_multiplier=2.0)
        f_ref, o_ref = field.splat(GRID, mode=mode, scale_multiplier=2.0, backend="torch")
        assert f_ti.dtype == torch.float32 and f_ti.shape == (7, 6, 5, c)
        torch.testing.assert_close(f_ti, f_ref, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(o_ti, o_ref, rtol=1e-4, atol=1e-5)


NAMES = ("means", "scales", "rotations", "opacities", "features")


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("which", range(5), ids=NAMES)
def test_gradcheck(mode, which, gen):
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.5, (4, 3, 3))
    params = random_field(gen, k=4, c=2, grid=grid, margin=0.3)
    params[1] = params[1].clamp(0.2, 0.8)

    def fn(x):
        p = list(params)
        p[which] = x
        feats, occ = splat(GaussianField(*p), grid, mode=mode)
        return feats, occ

    x = params[which].clone().requires_grad_()
    assert torch.autograd.gradcheck(fn, (x,), eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("mode", MODES)
def test_gradients_match_torch_reference(mode, gen):
    params = [t.requires_grad_() for t in random_field(gen, k=12, c=4)]
    # Means exactly on voxel centres: e = 1 there, a zero factor in the product; two of
    # them on one centre give two zero factors.
    with torch.no_grad():
        params[0][0] = torch.tensor(GRID.origin, **F64) + 2.5 * GRID.voxel_size
        params[0][1] = torch.tensor(GRID.origin, **F64) + 4.5 * GRID.voxel_size
        params[0][2] = params[0][1]
    wf = torch.randn(7, 6, 5, 4, generator=gen, dtype=torch.float64).to(DEVICE)
    wo = torch.randn(7, 6, 5, generator=gen, dtype=torch.float64).to(DEVICE)
    grads = {}
    for backend in ("taichi", "torch"):
        f, o = splat(GaussianField(*params), GRID, mode=mode, backend=backend)
        grads[backend] = torch.autograd.grad((f * wf).sum() + (o * wo).sum(), params)
    for name, a, b in zip(NAMES, grads["taichi"], grads["torch"]):
        assert a.abs().max() > 0, name
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10, msg=name)


@pytest.mark.parametrize("shape", [(8, 8, 5), (5, 4, 20), (3, 7, 4), (2, 3, 70)],
                         ids=["several-y-per-block", "one-y-per-block", "prime-y", "z-past-block-voxels"])
def test_block_layouts_match_torch_reference(shape, gen):
    """Blocks of several y rows, of one (Y prime, or Z near BLOCK_VOXELS) and columns deeper
    than BLOCK_VOXELS: values and gradients as the reference."""
    grid = VoxelGrid((-1.0, -2.0, 0.5), 0.5, shape)
    params = [t.requires_grad_() for t in random_field(gen, k=10, c=3, grid=grid)]
    wf = torch.randn(*shape, 3, generator=gen, dtype=torch.float64).to(DEVICE)
    wo = torch.randn(*shape, generator=gen, dtype=torch.float64).to(DEVICE)
    got = {}
    for backend in ("taichi", "torch"):
        f, o = splat(GaussianField(*params), grid, backend=backend)
        got[backend] = (f, o) + torch.autograd.grad((f * wf).sum() + (o * wo).sum(), params)
    assert got["torch"][1].abs().max() > 0.1
    for a, b in zip(got["taichi"], got["torch"]):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)


def test_truncation_and_min_radius_hand_made():
    """One isotropic Gaussian on a 1D row of voxels: known values, exact zeros past the cube."""
    grid = VoxelGrid((0.0, 0.0, 0.0), 1.0, (11, 1, 1))
    mean = torch.tensor([[5.5, 0.5, 0.5]], **F64)  # on voxel 5's centre
    field = GaussianField(mean, torch.full((1, 3), 0.5, **F64), torch.tensor([[1.0, 0, 0, 0]], **F64),
                          torch.tensor([0.8], **F64), torch.tensor([[2.0]], **F64))
    j = torch.arange(11, **F64)
    dense = 0.8 * torch.exp(-0.5 * (j - 5) ** 2 / 0.25)
    for backend in ("taichi", "torch"):
        # r = ceil(0.5 * 3 / 1) = 2: voxels 3..7
        _, occ = splat(field, grid, mode="sum", backend=backend)
        want = torch.where((j >= 3) & (j <= 7), dense, torch.zeros_like(dense))
        torch.testing.assert_close(occ[:, 0, 0], want, rtol=1e-12, atol=0)
        # min_radius 4 wins over 2: voxels 1..9, and 0 and 10 stay exactly 0
        feats, occ = splat(field, grid, mode="sum", min_radius=4, backend=backend)
        want = torch.where((j >= 1) & (j <= 9), dense, torch.zeros_like(dense))
        torch.testing.assert_close(occ[:, 0, 0], want, rtol=1e-12, atol=0)
        torch.testing.assert_close(feats[:, 0, 0, 0], 2.0 * want, rtol=1e-12, atol=0)
        # scale_multiplier 1: r = ceil(0.5) = 1, voxels 4..6
        _, occ = splat(field, grid, mode="sum", scale_multiplier=1.0, backend=backend)
        assert torch.nonzero(occ[:, 0, 0]).squeeze(1).tolist() == [4, 5, 6]
        # probabilistic: alpha = e (one Gaussian) and F = alpha * f; alpha = 1 on the mean's voxel
        feats, occ = splat(field, grid, mode="probabilistic", backend=backend)
        e = torch.where((j >= 3) & (j <= 7), dense / 0.8, torch.zeros_like(dense))
        torch.testing.assert_close(occ[:, 0, 0], e, rtol=1e-12, atol=0)
        assert occ[5, 0, 0] == 1.0
        torch.testing.assert_close(feats[:, 0, 0, 0], 2.0 * e, rtol=1e-12, atol=0)


def test_gaussian_outside_reaches_the_clamped_border_voxels():
    grid = VoxelGrid((0.0, 0.0, 0.0), 1.0, (6, 1, 1))
    field = GaussianField(torch.tensor([[-2.0, 0.5, 0.5]], **F64), torch.full((1, 3), 1.0, **F64),
                          torch.tensor([[1.0, 0, 0, 0]], **F64), torch.tensor([1.0], **F64), torch.ones(1, 1, **F64))
    for backend in ("taichi", "torch"):
        # centre clamps to voxel 0; r = 3: voxels 0..3
        _, occ = splat(field, grid, mode="sum", backend=backend)
        j = torch.arange(6, **F64)
        want = torch.where(j <= 3, torch.exp(-0.5 * (j + 0.5 + 2.0) ** 2), torch.zeros_like(j))
        torch.testing.assert_close(occ[:, 0, 0], want, rtol=1e-12, atol=0)


def test_features_vanish_where_the_density_sum_is_at_most_1e_9():
    """probabilistic: F = 0 where sum_i p_i <= 1e-9 even though alpha > 0 there (the specification's rule).

    One Gaussian of unit scale (|Sigma| = 1) and opacity 1e-6: p = 1e-6 (2 pi)^(-3/2) e,
    at most 1e-9 exactly where e <= 1e-3 (2 pi)^(3/2) = 0.0157, i.e. at voxels 3 or more
    from the mean (e = exp(-4.5) = 0.011 there; 0.135 at 2 voxels)."""
    grid = VoxelGrid((0.0, 0.0, 0.0), 1.0, (11, 1, 1))
    field = GaussianField(torch.tensor([[5.5, 0.5, 0.5]], **F64), torch.ones(1, 3, **F64),
                          torch.tensor([[1.0, 0, 0, 0]], **F64), torch.tensor([1e-6], **F64),
                          torch.tensor([[3.0]], **F64))
    j = torch.arange(11, **F64)
    e = torch.where((j >= 2) & (j <= 8), torch.exp(-0.5 * (j - 5) ** 2), torch.zeros_like(j))  # r = 3
    for backend in ("taichi", "torch"):
        feats, occ = splat(field, grid, backend=backend)
        torch.testing.assert_close(occ[:, 0, 0], e, rtol=1e-12, atol=0)
        want = torch.where((j >= 3) & (j <= 7), 3.0 * e, torch.zeros_like(j))
        torch.testing.assert_close(feats[:, 0, 0, 0], want, rtol=1e-12, atol=0)
        assert occ[2, 0, 0] > 0.01 and feats[2, 0, 0, 0] == 0, backend


@pytest.mark.parametrize("mode", MODES)
def test_torch_reference_chunks_equal_one_chunk(mode, gen, monkeypatch):
    """The reference split into many checkpointed chunks over Gaussians (as at paper scale)
    is the same function as one chunk: values and the gradients to all five inputs."""
    from engine.splat import _torch

    calls = []
    one_chunk = _torch._chunk
    monkeypatch.setattr(_torch, "_chunk", lambda *a: calls.append(len(a[0])) or one_chunk(*a))
    params = [t.requires_grad_() for t in random_field(gen, k=12, c=4)]
    wf = torch.randn(7, 6, 5, 4, generator=gen, dtype=torch.float64).to(DEVICE)
    wo = torch.randn(7, 6, 5, generator=gen, dtype=torch.float64).to(DEVICE)
    got = []
    for budget in (_torch.PAIR_BUDGET, 4 * 60):  # 60 pairs of 4 channels: a Gaussian or two per chunk
        calls.clear()
        f, o = _torch.splat_torch(GaussianField(*params), GRID, mode, 3.0, 1, pair_budget=budget)
        got.append((f, o) + torch.autograd.grad((f * wf).sum() + (o * wo).sum(), params))
        chunks = len(calls)
    assert chunks >= 6 and max(calls) <= 2  # forward and checkpoint recomputations, all small
    assert got[0][1].abs().max() > 0.1
    for name, a, b in zip(("features", "occupancy") + NAMES, *got):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-12, msg=name)


@pytest.mark.parametrize("mode", MODES)
def test_zero_opacity_is_skipped(mode, gen):
    params = random_field(gen, k=10)
    base = [t[:6] for t in params]
    more = [t.clone() for t in params]
    more[3][6:] = 0.0
    for backend in ("taichi", "torch"):
        f0, o0 = splat(GaussianField(*base), GRID, mode=mode, backend=backend)
        f1, o1 = splat(GaussianField(*more), GRID, mode=mode, backend=backend)
        torch.testing.assert_close(f1, f0, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(o1, o0, rtol=1e-12, atol=1e-14)
    # all-zero opacities: even alpha (which ignores opacity) stays 0
    alone = [t.clone() for t in params]
    alone[3].zero_()
    f, o = splat(GaussianField(*alone), GRID, mode=mode)
    assert not f.any() and not o.any()


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("backend", ["taichi", "torch"])
def test_empty_field(mode, backend):
    params = [torch.zeros(0, n, **F64, requires_grad=True) for n in (3, 3, 4)]
    params += [torch.zeros(0, **F64, requires_grad=True), torch.zeros(0, 5, **F64, requires_grad=True)]
    f, o = splat(GaussianField(*params), GRID, mode=mode, backend=backend)
    assert f.shape == (7, 6, 5, 5) and o.shape == (7, 6, 5)
    assert not f.any() and not o.any()
    (f.sum() + o.sum()).backward()
    assert params[4].grad is not None and params[4].grad.shape == (0, 5)


def _one_field():
    return GaussianField(torch.zeros(1, 3, **F64), torch.ones(1, 3, **F64), torch.tensor([[1.0, 0, 0, 0]], **F64),
                         torch.ones(1, **F64), torch.ones(1, 2, **F64))


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(mode="max"), ValueError, "mode"),
    (dict(backend="jax"), ValueError, "backend"),
    (dict(scale_multiplier=0.0), ValueError, "scale_multiplier"),
    (dict(scale_multiplier=float("nan")), ValueError, "scale_multiplier"),
    (dict(min_radius=-1), ValueError, "min_radius"),
    (dict(min_radius=1.5), ValueError, "min_radius"),
])
def test_bad_arguments(kwargs, error, match):
    with pytest.raises(error, match=match):
        splat(_one_field(), GRID, **kwargs)


def test_bad_grid_and_field():
    with pytest.raises(TypeError, match="grid"):
        splat(_one_field(), (0, 0, 0))
    with pytest.raises(TypeError, match="field"):
        splat({"means": torch.zeros(1, 3)}, GRID)


@requires_cuda
@pytest.mark.parametrize("mode", MODES)
def test_cuda_matches_reference(mode, gen):
    params = random_field(gen, device="cuda")
    field = GaussianField(*params)
    if engine.current_arch() != "cuda":
        # The engine runs on the CPU in this process: CUDA tensors are refused, naming the fix.
        with pytest.raises(engine.BackendUnavailableError, match="engine.init"):
            splat(field, GRID, mode=mode)
        return
    f_ti, o_ti = splat(field, GRID, mode=mode)
    f_ref, o_ref = splat(field, GRID, mode=mode, backend="torch")
    torch.testing.assert_close(f_ti, f_ref, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(o_ti, o_ref, rtol=1e-10, atol=1e-12)


@requires_cuda
@pytest.mark.parametrize("mode", MODES)
def test_cuda_gradients_match_reference(mode, gen):
    if engine.current_arch() != "cuda":
        pytest.skip("the engine runs on the CPU in this process (set SGETAICHI_TEST_ARCH=cuda)")
    params = [t.requires_grad_() for t in random_field(gen, k=12, c=4, device="cuda")]
    grads = {}
    for backend in ("taichi", "torch"):
        f, o = splat(GaussianField(*params), GRID, mode=mode, backend=backend)
        grads[backend] = torch.autograd.grad(f.square().sum() + o.sum(), params)
    for name, a, b in zip(NAMES, grads["taichi"], grads["torch"]):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10, msg=name)


def test_bins_hold_each_touched_block_once(gen):
    """Every (block, Gaussian) whose cube meets the 3D block appears exactly once, in Gaussian order."""
    from engine.splat._prepare import reach_cubes
    from engine.splat._taichi import bin_gaussians, block_counts

    means, scales, *_ = random_field(gen, k=30, device="cpu")  # binning is torch work: CPU suffices
    lo, hi = reach_cubes(means, scales, GRID, 3.0, 1)
    block = (2, 4, 3)  # partial blocks on every axis of the 7 x 6 x 5 grid
    entry, start = bin_gaussians(lo, hi, GRID.shape, block)
    nbx, nby, nbz = block_counts(GRID.shape, block)
    assert len(start) - 1 == nbx * nby * nbz == 4 * 2 * 2
    want = []
    for b in range(len(start) - 1):
        bi, bj, bk = b // (nby * nbz), (b // nbz) % nby, b % nbz
        b_lo = torch.tensor([bi * block[0], bj * block[1], bk * block[2]])
        b_hi = b_lo + torch.tensor(block) - 1
        meets = ((lo <= b_hi) & (hi >= b_lo)).all(1)
        want.append(torch.nonzero(meets).squeeze(1).tolist())
    got = [entry[start[b]:start[b + 1]].tolist() for b in range(len(start) - 1)]
    assert got == want


@pytest.mark.parametrize("shape", [(7, 6, 5), (3, 200, 16), (2, 7, 16), (2, 3, 100), (4, 100, 8)])
def test_blocks_are_contiguous_output_rows(shape):
    """Blocks are (1, by, Z), by the largest divisor of Y with by * Z <= BLOCK_VOXELS (else 1):
    block-major slots are then the flat voxel order, with no partial block."""
    from engine.splat._taichi import BLOCK_VOXELS, block_counts, block_shape

    bx, by, bz = block_shape(shape)
    assert (bx, bz) == (1, shape[2]) and shape[1] % by == 0
    assert by == 1 or by * bz <= BLOCK_VOXELS
    assert not any(shape[1] % d == 0 and d * bz <= BLOCK_VOXELS for d in range(by + 1, shape[1] + 1))
    nbx, nby, nbz = block_counts(shape, (bx, by, bz))
    assert nbx * nby * nbz * bx * by * bz == shape[0] * shape[1] * shape[2]


def test_waves_cover_consecutive_blocks_within_budget():
    from engine.splat._taichi import _waves

    counts = torch.tensor([3, 0, 7, 7, 2, 9, 1, 1, 4])
    start = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(counts, 0)])
    waves = _waves(start, bv=4, budget=80)
    assert waves[0][0] == 0 and waves[-1][1] == len(counts)
    for (b0, b1, w), nxt in zip(waves, waves[1:] + [(len(counts),)]):
        assert b1 == nxt[0] and b1 > b0  # consecutive, none empty
        assert w == max(1, int(counts[b0:b1].max()))
        assert (b1 - b0) * 4 * w <= 80 or b1 - b0 == 1
