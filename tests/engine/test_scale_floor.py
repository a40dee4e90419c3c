"""Scales below engine.geometry.SCALE_FLOOR: splat and render_depth clamp them, in both backends."""
import pytest
import torch

from engine import Cameras, GaussianField, VoxelGrid
from engine.geometry import SCALE_FLOOR, random_rotations
from engine.raster import render_depth
from engine.splat import splat
from tests.conftest import DEVICE

GRID = VoxelGrid((-1.0, -1.0, -1.0), 0.5, (4, 4, 4))
TINY = (1e-7, 1e-8, 1e-15, 1e-20, 1e-30)


def _tensors(gen, tiny: float, dtype, k=8):
    """Gaussians with some axes at ``tiny``, two means on voxel centres (e = 1 there)."""
    means = -0.9 + 1.8 * torch.rand(k, 3, generator=gen, dtype=torch.float64)
    means[:2] = torch.tensor([[0.25, -0.25, 0.25], [-0.75, 0.25, 0.75]], dtype=torch.float64)
    scales = 0.1 + 0.6 * torch.rand(k, 3, generator=gen, dtype=torch.float64)
    small = torch.rand(k, 3, generator=gen) < 0.5
    small[:2] = True
    scales = torch.where(small, torch.full_like(scales, tiny), scales)
    rot = random_rotations(k, gen, torch.float64)
    op = 0.1 + 0.8 * torch.rand(k, generator=gen, dtype=torch.float64)
    feats = torch.randn(k, 3, generator=gen, dtype=torch.float64)
    return [t.to(DEVICE, dtype).requires_grad_() for t in (means, scales, rot, op, feats)], small.to(DEVICE)


def _splat(params, mode, backend):
    f, o = splat(GaussianField(*params), GRID, mode=mode, backend=backend)
    w = torch.linspace(-1.0, 1.0, f.numel(), dtype=f.dtype, device=f.device).view_as(f)
    grads = torch.autograd.grad((f * w).sum() + (o * o).sum(), params)
    return f, o, grads


def _cameras(dtype):
    k = torch.tensor([[[30.0, 0, 16.0], [0, 30.0, 12.0], [0, 0, 1]]], dtype=torch.float64)
    w2c = torch.eye(4, dtype=torch.float64)[None].clone()
    w2c[0, 2, 3] = 3.0  # the Gaussians (|x| < 1) lie 2-4 m in front
    return Cameras(k.to(DEVICE, dtype), w2c.to(DEVICE, dtype), 32, 24)


def _render(params, backend):
    d, a = render_depth(GaussianField(*params[:4]), _cameras(params[0].dtype), backend=backend)
    grads = torch.autograd.grad(d.sum() + (a * a).sum(), params[:4])
    return d, a, grads


def _finite(*ts):
    return all(bool(torch.isfinite(t).all()) for t in ts)


@pytest.mark.parametrize("mode", ["probabilistic", "sum"])
@pytest.mark.parametrize("tiny", TINY)
def test_float32_splat_of_tiny_scales_is_finite(mode, tiny):
    """Before the floor: NaN features at 1e-15 m and NaN gradients at 1e-8 m in float32."""
    params, _ = _tensors(torch.Generator().manual_seed(1), tiny, torch.float32)
    for backend in ("taichi", "torch"):
        f, o, grads = _splat(params, mode, backend)
        assert _finite(f, o, *grads), (backend, tiny)
        assert float(o.detach().max()) > 0.05  # the Gaussians on voxel centres are there


@pytest.mark.parametrize("mode", ["probabilistic", "sum"])
@pytest.mark.parametrize("tiny", TINY)
def test_splat_below_the_floor_equals_the_floor_in_both_backends_float64(mode, tiny):
    gen = torch.Generator().manual_seed(2)
    params, small = _tensors(gen, tiny, torch.float64)
    at_floor = [t.detach().clone().requires_grad_() for t in params]
    with torch.no_grad():
        at_floor[1][small] = SCALE_FLOOR
    f_ti, o_ti, g_ti = _splat(params, mode, "taichi")
    f_ref, o_ref, g_ref = _splat(params, mode, "torch")
    f_fl, o_fl, g_fl = _splat(at_floor, mode, "torch")
    assert _finite(f_ti, o_ti, *g_ti)
    torch.testing.assert_close(f_ti, f_ref, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(o_ti, o_ref, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(f_ti, f_fl, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(o_ti, o_fl, rtol=1e-10, atol=1e-12)
    for name, a, b in zip(("means", "scales", "rotations", "opacities", "features"), g_ti, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10, msg=name)
    # No gradient reaches a scale below the floor; the others keep theirs.
    assert float(g_ti[1][small].abs().max()) == 0.0
    assert float(g_ti[1][~small].abs().max()) > 0.0


@pytest.mark.parametrize("tiny", TINY)
def test_render_below_the_floor_equals_the_floor_in_both_backends(tiny):
    params, small = _tensors(torch.Generator().manual_seed(3), tiny, torch.float64)
    at_floor = [t.detach().clone().requires_grad_() for t in params]
    with torch.no_grad():
        at_floor[1][small] = SCALE_FLOOR
    d_ti, a_ti, g_ti = _render(params, "taichi")
    d_ref, a_ref, g_ref = _render(params, "torch")
    d_fl, a_fl, _ = _render(at_floor, "taichi")
    assert float(a_ti.detach().max()) > 0.05
    torch.testing.assert_close(d_ti, d_ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(a_ti, a_ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(d_ti, d_fl, rtol=0, atol=0)
    torch.testing.assert_close(a_ti, a_fl, rtol=0, atol=0)
    for a, b in zip(g_ti, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)
    assert float(g_ti[1][small].abs().max()) == 0.0
    for dtype in (torch.float32, torch.float64):
        p32, _ = _tensors(torch.Generator().manual_seed(3), tiny, dtype)
        for backend in ("taichi", "torch"):
            d, a, grads = _render(p32, backend)
            assert _finite(d, a, *grads), (dtype, backend)


def test_the_floor_is_documented_in_metres():
    assert SCALE_FLOOR == 1e-6
    for fn in (splat, render_depth):
        assert "SCALE_FLOOR" in fn.__doc__ and "1e-6 m" in fn.__doc__
