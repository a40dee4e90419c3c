"""Depth rendering: the tiled Taichi compositor against the brute-force torch reference."""
import math

import pytest
import torch

import engine
from engine import Cameras, GaussianField
from engine.geometry import random_rotations
from engine.raster import bin_gaussians, composite, project_gaussians, render_depth
import engine.raster._torch as raster_torch

from tests.conftest import requires_cuda

F64 = torch.float64


def _cameras(device, dtype=F64, width=37, height=29):
    """Two cameras: one at the origin, one moved and turned 8 degrees about y; principal points off centre."""
    k = torch.tensor([[[30.0, 0, 17.0], [0, 32.0, 15.5], [0, 0, 1]],
                      [[26.0, 0, 20.0], [0, 25.0, 13.0], [0, 0, 1]]], dtype=F64)
    a = math.radians(8.0)
    w2c = torch.eye(4, dtype=F64).repeat(2, 1, 1)
    w2c[1, :3, :3] = torch.tensor([[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]],
                                  dtype=F64)
    w2c[1, :3, 3] = torch.tensor([0.4, -0.2, 0.3], dtype=F64)
    return Cameras(k.to(device, dtype), w2c.to(device, dtype), width, height)


def _field(gen, k, device, dtype=F64, opacity=(0.0, 1.0), scale=(0.1, 0.8), spread=(3.0, 2.2), depth=(3.0, 9.0)):
    u = lambda *s: torch.rand(*s, generator=gen, dtype=F64)  # noqa: E731
    z = depth[0] + (depth[1] - depth[0]) * u(k)
    xy = (2 * u(k, 2) - 1) * torch.tensor(spread, dtype=F64) * z[:, None] / 6
    means = torch.cat([xy, z[:, None]], dim=1)
    scales = scale[0] + (scale[1] - scale[0]) * u(k, 3)
    rots = random_rotations(k, gen, F64)
    opac = opacity[0] + (opacity[1] - opacity[0]) * u(k)
    return GaussianField(*(t.to(device, dtype) for t in (means, scales, rots, opac)))


def _leaves(field):
    return [t.detach().clone().requires_grad_() for t in (field.means, field.scales, field.rotations, field.opacities)]


def _render_and_grads(params, cams, backend, weights, **kw):
    depth, alpha = render_depth(GaussianField(*params), cams, backend=backend, **kw)
    loss = (depth * weights[0]).sum() + (alpha * weights[1]).sum()
    return depth, alpha, torch.autograd.grad(loss, params)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_values_and_gradients_match_reference(seed, device):
    gen = torch.Generator().manual_seed(seed)
    cams = _cameras(device)
    field = _field(gen, 24, device)
    weights = [torch.rand(2, 29, 37, generator=gen, dtype=F64).to(device) for _ in range(2)]
    params = _leaves(field)
    d_ref, a_ref, g_ref = _render_and_grads(params, cams, "torch", weights)
    assert (a_ref > 0.5).float().mean() > 0.1  # a scene with real overlap, not an empty image
    d, a, g = _render_and_grads(params, cams, "taichi", weights)
    torch.testing.assert_close(d, d_ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(a, a_ref, rtol=1e-10, atol=1e-10)
    for name, x, y in zip(("means", "scales", "rotations", "opacities"), g, g_ref):
        torch.testing.assert_close(x, y, rtol=1e-8, atol=1e-8, msg=lambda m: f"{name}: {m}")


@pytest.mark.parametrize("layout", ["tile", "pixel"])
def test_both_layouts_equal_reference_with_stop_and_cap(layout, device, monkeypatch):
    """Dense opaque layers: the stop rule (T <= 1e-4) and the alpha cap both act."""
    gen = torch.Generator().manual_seed(7)
    cams = _cameras(device, width=21, height=18)
    field = _field(gen, 40, device, opacity=(0.9, 1.0), scale=(0.4, 1.2), spread=(1.0, 1.0))
    params = _leaves(field)
    proj = project_gaussians(*params[:3], cams.intrinsics, cams.world_to_cam, cams.width, cams.height, 0.01, 1e10)
    opac = params[3].expand(2, -1)
    bins = bin_gaussians(proj.means2d.detach(), proj.variances.detach(), proj.depths.detach(), opac.detach(),
                         proj.valid, cams.width, cams.height)
    d, a = composite(proj.means2d, proj.conics, opac, proj.depths, bins, cams.width, cams.height, 0.999, layout=layout)
    gen_w = torch.Generator().manual_seed(8)
    w = [torch.rand(2, 18, 21, generator=gen_w, dtype=F64).to(device) for _ in range(2)]
    g = torch.autograd.grad((d * w[0]).sum() + (a * w[1]).sum(), params)
    d_ref, a_ref, g_ref = _render_and_grads(params, cams, "torch", w)
    torch.testing.assert_close(d, d_ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(a, a_ref, rtol=1e-10, atol=1e-10)
    for x, y in zip(g, g_ref):
        torch.testing.assert_close(x, y, rtol=1e-7, atol=1e-7)
    assert float(a.detach().max()) < 1 - 1e-4  # the stop rule keeps T above 1e-4 ...
    monkeypatch.setattr(raster_torch, "T_MIN", 0.0)
    _, a_nostop = render_depth(field, cams, backend="torch")
    assert float(a_nostop.max()) > 1 - 1e-4  # ... where compositing everything would not


def test_gradcheck_taichi(device):
    gen = torch.Generator().manual_seed(3)
    cams = _cameras(device, width=11, height=9).scaled(0.4)
    cams = Cameras(cams.intrinsics, cams.world_to_cam, 11, 9)
    field = _field(gen, 4, device, opacity=(0.3, 0.7), scale=(0.3, 0.8), spread=(1.0, 1.0))
    params = _leaves(field)
    depth, _ = render_depth(field, cams)
    assert float((depth > 0).float().mean()) > 0.3  # the Gaussians do cover the small images

    def fn(means, scales, rotations, opacities):
        depth, alpha = render_depth(GaussianField(means, scales, rotations, opacities), cams, expected=False)
        return depth, alpha

    assert torch.autograd.gradcheck(fn, params, eps=1e-6, atol=1e-5, rtol=1e-4)

    def fn_expected(means, opacities):
        return render_depth(GaussianField(means, params[1], params[2], opacities), cams, expected=True)[0]

    assert torch.autograd.gradcheck(fn_expected, (params[0], params[3]), eps=1e-6, atol=1e-5, rtol=1e-4,
                                    fast_mode=True)


def _one(device, mean, scale, opacity, rotation=(1.0, 0, 0, 0)):
    t = lambda v: torch.tensor(v, dtype=F64, device=device)  # noqa: E731
    return GaussianField(t([mean]), t([scale]), t([rotation]), t([opacity]))


def _centred_camera(device, f=40.0, width=41, height=31):
    k = torch.tensor([[[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]], dtype=F64, device=device)
    return Cameras(k, torch.eye(4, dtype=F64, device=device)[None], width, height)


@pytest.mark.parametrize("backend", ["taichi", "torch"])
def test_analytic_opaque_gaussian_gives_its_distance(backend, device):
    cam = _centred_camera(device)
    field = _one(device, [0.0, 0.0, 10.0], [2.0, 2.0, 2.0], 1.0)
    ed, alpha = render_depth(field, cam, backend=backend, expected=True)
    depth, _ = render_depth(field, cam, backend=backend)
    assert float(ed[0, 15, 20]) == pytest.approx(10.0, abs=1e-9)  # pixel centre (20.5, 15.5) = the mean
    assert float(alpha[0, 15, 20]) == pytest.approx(0.999, abs=1e-12)  # the cap
    assert float(depth[0, 15, 20]) == pytest.approx(0.999 * 10.0, abs=1e-9)
    _, alpha_half = render_depth(field, cam, backend=backend, alpha_cap=0.5)
    assert float(alpha_half[0, 15, 20]) == pytest.approx(0.5, abs=1e-12)


@pytest.mark.parametrize("backend", ["taichi", "torch"])
def test_analytic_alpha_profile(backend, device):
    """On the axis J = diag(f/z): Sigma2D = (f s / z)^2 I + 0.3, alpha = o exp(-d^2 / (2 Sigma2D))."""
    f, s, z, o = 40.0, 0.3, 8.0, 0.8
    cam = _centred_camera(device, f=f)
    _, alpha = render_depth(_one(device, [0.0, 0.0, z], [s, s, s], o), cam, backend=backend)
    var = (f * s / z) ** 2 + 0.3
    for du, dv in [(0, 0), (1, 0), (2, 1), (3, -2), (0, 4)]:
        want = o * math.exp(-0.5 * (du * du + dv * dv) / var)
        want = want if want >= 1 / 255 else 0.0
        assert float(alpha[0, 15 + dv, 20 + du]) == pytest.approx(want, abs=1e-12)


@pytest.mark.parametrize("backend", ["taichi", "torch"])
def test_near_opaque_gaussian_hides_far_one(backend, device):
    cam = _centred_camera(device)
    near = _one(device, [0.0, 0.0, 5.0], [1.5, 1.5, 1.5], 1.0)
    far = _one(device, [0.0, 0.0, 10.0], [3.0, 3.0, 3.0], 0.9)
    both = GaussianField(*(torch.cat([a, b]) for a, b in zip(
        (far.means, far.scales, far.rotations, far.opacities), (near.means, near.scales, near.rotations, near.opacities))))
    depth, alpha = render_depth(both, cam, backend=backend)
    a_far = float(render_depth(far, cam, backend=backend)[1][0, 15, 20])
    assert float(depth[0, 15, 20]) == pytest.approx(0.999 * 5.0 + 0.001 * a_far * 10.0, abs=1e-9)
    assert float(render_depth(both, cam, backend=backend, expected=True)[0][0, 15, 20]) < 5.01


@pytest.mark.parametrize("backend", ["taichi", "torch"])
def test_equal_depths_go_by_gaussian_index(backend, device):
    """Two Gaussians at the same depth: the first by index is composited first, and the stop rule
    (0.05 * 0.001 <= 1e-4) drops the second, so the order shows in alpha at the centre."""
    cam = _centred_camera(device)
    a = _one(device, [0.0, 0.0, 6.0], [2.0, 2.0, 2.0], 0.95)
    b = _one(device, [0.0, 0.0, 6.0], [1.0, 1.0, 1.0], 1.0)
    cat = lambda x, y: GaussianField(*(torch.cat([p, q]) for p, q in zip(  # noqa: E731
        (x.means, x.scales, x.rotations, x.opacities), (y.means, y.scales, y.rotations, y.opacities))))
    assert float(render_depth(cat(a, b), cam, backend=backend)[1][0, 15, 20]) == pytest.approx(0.95, abs=1e-12)
    assert float(render_depth(cat(b, a), cam, backend=backend)[1][0, 15, 20]) == pytest.approx(0.999, abs=1e-12)


def test_behind_outside_and_culled_gaussians_contribute_nothing(device):
    gen = torch.Generator().manual_seed(5)
    cams = _cameras(device)
    field = _field(gen, 10, device)
    extra = GaussianField(
        torch.tensor([[0.0, 0.0, -4.0], [60.0, 0.0, 5.0], [0.0, -50.0, 4.0], [0.0, 0.0, 500.0]], dtype=F64, device=device),
        torch.full((4, 3), 0.5, dtype=F64, device=device), torch.tensor([[1.0, 0, 0, 0]] * 4, dtype=F64, device=device),
        torch.full((4,), 0.9, dtype=F64, device=device))
    params = [torch.cat([a, b]).detach().requires_grad_() for a, b in zip(
        _leaves(field), (extra.means, extra.scales, extra.rotations, extra.opacities))]
    for backend in ("taichi", "torch"):
        d0, a0 = render_depth(field, cams, backend=backend, far=100.0)
        d1, a1 = render_depth(GaussianField(*params), cams, backend=backend, far=100.0)
        torch.testing.assert_close(d1, d0, rtol=0, atol=1e-12)
        torch.testing.assert_close(a1, a0, rtol=0, atol=1e-12)
        grads = torch.autograd.grad(d1.sum() + a1.sum(), params)
        for g in grads:
            assert torch.isfinite(g).all() and float(g[10:].abs().max()) == 0.0
    d, a = render_depth(extra, cams, far=100.0)
    assert float(d.abs().max()) == 0.0 and float(a.abs().max()) == 0.0
    d, a = render_depth(field, cams, near=50.0)  # everything nearer than the near plane
    assert float(a.abs().max()) == 0.0


def test_result_does_not_depend_on_tile_boundaries(device):
    """Pad the image by 5 columns left and 3 rows top (principal point moved with it): the crop is the same."""
    gen = torch.Generator().manual_seed(11)
    field = _field(gen, 20, device, spread=(1.5, 1.2))
    cams = _cameras(device)
    d, a = render_depth(field, cams)
    k = cams.intrinsics.clone()
    k[:, 0, 2] += 5
    k[:, 1, 2] += 3
    # the Jacobian clamp depends on the image size; these Gaussians stay well inside both limits
    shifted = Cameras(k, cams.world_to_cam, cams.width + 5, cams.height + 3)
    d2, a2 = render_depth(field, shifted)
    torch.testing.assert_close(d2[:, 3:, 5:], d, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(a2[:, 3:, 5:], a, rtol=1e-10, atol=1e-10)


def test_huge_gaussian_spanning_many_tiles(device):
    cam = _centred_camera(device, f=60.0, width=70, height=53)
    gen = torch.Generator().manual_seed(2)
    small = _field(gen, 6, device, spread=(1.0, 1.0), opacity=(0.5, 0.9))
    big = _one(device, [0.3, -0.2, 7.0], [3.0, 0.7, 2.0], 0.6, rotation=(0.9, 0.3, -0.2, 0.1))
    field = GaussianField(*(torch.cat([a, b]) for a, b in zip(
        (small.means, small.scales, small.rotations, small.opacities), (big.means, big.scales, big.rotations, big.opacities))))
    d, a = render_depth(field, cam)
    d_ref, a_ref = render_depth(field, cam, backend="torch")
    assert float((a_ref > 1 / 255).float().mean()) > 0.9  # the big one covers the image: all 20 tiles
    torch.testing.assert_close(d, d_ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(a, a_ref, rtol=1e-10, atol=1e-10)


def test_float32_close_to_float64_reference(device):
    gen = torch.Generator().manual_seed(4)
    field = _field(gen, 30, device, opacity=(0.1, 0.95))
    cams = _cameras(device)
    weights = [torch.rand(2, 29, 37, generator=gen, dtype=F64).to(device) for _ in range(2)]
    d_ref, a_ref, g_ref = _render_and_grads(_leaves(field), cams, "torch", weights)
    f32 = GaussianField(*(t.float() for t in (field.means, field.scales, field.rotations, field.opacities)))
    d, a, g = _render_and_grads(_leaves(f32), cams.to(torch.float32), "taichi", [w.float() for w in weights])
    assert d.dtype == torch.float32 and g[0].dtype == torch.float32
    # a float32 alpha right at the 1/255 skip threshold may flip; everything else agrees to rounding
    d, a, d_ref, a_ref = d.detach(), a.detach(), d_ref.detach(), a_ref.detach()
    assert float((a.double() - a_ref).abs().mean()) < 1e-5
    assert float((d.double() - d_ref).abs().mean()) < 1e-4
    for x, y in zip(g, g_ref):
        assert float((x.double() - y).norm() / y.norm()) < 1e-3


def test_expected_depth_and_empty_field(device):
    gen = torch.Generator().manual_seed(6)
    field = _field(gen, 12, device)
    cams = _cameras(device)
    d, a = render_depth(field, cams)
    ed, a2 = render_depth(field, cams, expected=True)
    torch.testing.assert_close(ed, d / a.clamp_min(1e-10))
    torch.testing.assert_close(a2, a)
    empty = GaussianField(*(torch.zeros(0, c, dtype=F64, device=device) for c in (3, 3, 4)),
                          torch.zeros(0, dtype=F64, device=device))
    for backend in ("taichi", "torch"):
        d, a = render_depth(empty, cams, backend=backend)
        assert d.shape == (2, 29, 37) and float(d.abs().max()) == 0 and float(a.abs().max()) == 0


@pytest.mark.parametrize("kwargs, exc, name", [
    (dict(backend="cuda"), ValueError, "backend"), (dict(near=0.0), ValueError, "near"),
    (dict(near=float("nan")), ValueError, "near"), (dict(far=0.001), ValueError, "far"),
    (dict(alpha_cap=0.0), ValueError, "alpha_cap"), (dict(alpha_cap=1.5), ValueError, "alpha_cap"),
])
def test_bad_arguments_name_themselves(kwargs, exc, name, device):
    field = _field(torch.Generator().manual_seed(0), 3, device)
    with pytest.raises(exc, match=name):
        render_depth(field, _cameras(device), **kwargs)


def test_bad_field_cameras_and_layout(device):
    field = _field(torch.Generator().manual_seed(0), 3, device)
    cams = _cameras(device)
    with pytest.raises(TypeError, match="field"):
        render_depth(field.means, cams)
    with pytest.raises(TypeError, match="cameras"):
        render_depth(field, cams.intrinsics)
    proj = project_gaussians(field.means, field.scales, field.rotations, cams.intrinsics, cams.world_to_cam, 37, 29,
                             0.01, 1e10)
    opac = field.opacities.expand(2, -1)
    bins = bin_gaussians(proj.means2d, proj.variances, proj.depths, opac, proj.valid, 37, 29)
    with pytest.raises(ValueError, match="layout"):
        composite(proj.means2d, proj.conics, opac, proj.depths, bins, 37, 29, 0.999, layout="warp")


def test_jacobian_clamp_is_gsplats_asymmetric_one():
    """A Gaussian far left of an off-centre camera: tx is clamped at -(cx/fx + 0.3 W/(2 fx)) z."""
    fx, cx, w, z, s = 20.0, 5.0, 30, 4.0, 0.5
    k = torch.tensor([[[fx, 0, cx], [0, fx, 10.0], [0, 0, 1]]], dtype=F64)
    means = torch.tensor([[-8.0, 0.0, z]], dtype=F64)
    proj = project_gaussians(means, torch.full((1, 3), s, dtype=F64), torch.tensor([[1.0, 0, 0, 0]], dtype=F64),
                             k, torch.eye(4, dtype=F64)[None], w, 20, 0.01, 1e10)
    tx = z * -(cx / fx + 0.3 * w / (2 * fx))
    j00, j02 = fx / z, -fx * tx / z ** 2
    want = (j00 ** 2 + j02 ** 2) * s * s + 0.3
    assert float(proj.variances[0, 0, 0]) == pytest.approx(want, rel=1e-12)
    assert float(proj.means2d[0, 0, 0]) == pytest.approx(fx * -8.0 / z + cx, rel=1e-12)  # the mean is not clamped


@requires_cuda
def test_cuda_matches_cpu_reference():
    if engine.current_arch() != "cuda":
        pytest.skip("the engine runs on the CPU in this process; set SGETAICHI_TEST_ARCH=cuda")
    gen = torch.Generator().manual_seed(0)
    field = _field(gen, 24, torch.device("cpu"))
    cams = _cameras(torch.device("cpu"))
    d_ref, a_ref = render_depth(field, cams, backend="torch")
    for dtype, tol in ((F64, 1e-10), (torch.float32, 1e-3)):
        fc = GaussianField(*(t.to("cuda", dtype) for t in (field.means, field.scales, field.rotations, field.opacities)))
        d, a = render_depth(fc, cams.to(dtype=dtype, device="cuda"))
        torch.testing.assert_close(a.cpu().double(), a_ref, rtol=tol, atol=tol)
        torch.testing.assert_close(d.cpu().double(), d_ref, rtol=tol, atol=tol * 10)


def test_footprint_contains_every_pixel_alpha_reaches():
    """Brute force over pixels: alpha >= 1/255 only inside the opacity-aware box, for opacities near 1/255 too."""
    from engine.raster._tiles import pixel_boxes

    gen = torch.Generator().manual_seed(9)
    cams = _cameras(torch.device("cpu"), width=40, height=30)
    field = _field(gen, 60, torch.device("cpu"), opacity=(0.0, 1.0), scale=(0.05, 1.5))
    opac = torch.cat([field.opacities[:40], torch.tensor([1 / 255 * 1.0001, 0.005, 0.01, 0.02] * 5, dtype=F64)])
    proj = project_gaussians(field.means, field.scales, field.rotations, cams.intrinsics, cams.world_to_cam, 40, 30,
                             0.01, 1e10)
    o = opac.expand(2, -1)
    u0, u1, v0, v1 = pixel_boxes(proj.means2d, proj.variances, o, proj.valid, 40, 30)
    vs, us = torch.meshgrid(torch.arange(30, dtype=F64), torch.arange(40, dtype=F64), indexing="ij")
    dx = proj.means2d[..., 0, None, None] - (us + 0.5)
    dy = proj.means2d[..., 1, None, None] - (vs + 0.5)
    c = proj.conics[..., None, None, :]
    alpha = o[..., None, None] * torch.exp(-(0.5 * (c[..., 0] * dx * dx + c[..., 2] * dy * dy) + c[..., 1] * dx * dy))
    reach = (alpha >= 1 / 255) & proj.valid[..., None, None]
    ui, vi = us.long(), vs.long()
    inside = (ui >= u0[..., None, None]) & (ui <= u1[..., None, None]) & (vi >= v0[..., None, None]) \
        & (vi <= v1[..., None, None])
    assert int(reach.sum()) > 1000
    assert not bool((reach & ~inside).any())
    # and the box is not loose: gsplat's 3.33-sigma box would be at least as large
    assert float(inside.sum()) < 1.5 * float(reach.sum())
