"""Shapes, values and gradients of the model's small modules on tiny inputs."""
import math

import pytest
import torch

import engine
from sgetaichi.models.attention import MultiHeadAttention, sliding_window_attention, window_attention
from sgetaichi.models.camera_geometry import feature_pixel_centres, project, unproject
from sgetaichi.models.gaussian_head import GaussianHead, inverse_sigmoid
from sgetaichi.models.lifting import (Lifting, depth_loss, downsample_lidar_depth, oracle_depth_prob,
                                     pool_frustum)
from sgetaichi.models.mask_decoder import sample_volume
from sgetaichi.models.neck import FPNNeck
from sgetaichi.models.pyramid3d import Pyramid3D, StridedConv3d
from sgetaichi.models.query_sampling import feature_priority, sample_voxels, thin_priority

from synthetic import cam_to_ego

GRID = engine.VoxelGrid.from_range([-8, -8, -1, 8, 8, 3], 1.0)


def _grads_ok(*tensors):
    return all(t.grad is not None and bool(torch.isfinite(t.grad).all()) and float(t.grad.abs().sum()) > 0
               for t in tensors)


def test_neck_fuses_to_stride_16():
    neck = FPNNeck([16, 32], 24)
    c4 = torch.rand(2, 16, 4, 6, requires_grad=True)
    c5 = torch.rand(2, 32, 2, 3, requires_grad=True)
    out = neck([c4, c5])
    assert out.shape == (2, 24, 4, 6)
    out.sum().backward()
    assert _grads_ok(c4, c5)


def test_unproject_then_project_is_identity():
    k = torch.tensor([[[50.0, 0, 40], [0, 50, 20], [0, 0, 1]]]).expand(1, 2, 3, 3)
    c2e = torch.stack([cam_to_ego(0.3), cam_to_ego(2.0)]).float()[None]
    uv = feature_pixel_centres(3, 4, 16)
    pts = unproject(uv, torch.tensor([2.0, 7.0]), k, c2e)  # (1, 2, 2, 3, 4, 3)
    for cam in range(2):
        p = pts[:, cam].reshape(1, -1, 3)
        uv2, z = project(p, k, c2e)
        assert torch.allclose(uv2[0, cam], uv.expand(2, 3, 4, 2).reshape(-1, 2), atol=1e-3)
        assert torch.allclose(z[0, cam], torch.tensor([2.0, 7.0]).repeat_interleave(12), atol=1e-4)
    # the front camera's optical axis points along ego +x
    centre = unproject(torch.tensor([[[40.0, 20.0]]]), torch.tensor([5.0]), k, c2e)[0, 0, 0, 0, 0]
    assert torch.allclose(centre, torch.tensor([5 * math.cos(0.3), 5 * math.sin(0.3), 1.5]), atol=1e-4)


def test_pool_frustum_sums_into_the_right_voxels():
    pts = torch.tensor([[[0.5, 0.5, 0.5], [0.6, 0.4, 0.2], [-7.5, 7.5, 2.5], [100.0, 0, 0]]])
    vals = torch.tensor([[[1.0, 0.0], [2.0, 1.0], [3.0, 5.0], [9.0, 9.0]]], requires_grad=True)
    vol = pool_frustum(vals, pts, GRID)
    assert vol.shape == (1, 2, 16, 16, 4)
    assert torch.allclose(vol[0, :, 8, 8, 1], torch.tensor([3.0, 1.0]))
    assert torch.allclose(vol[0, :, 0, 15, 3], torch.tensor([3.0, 5.0]))
    assert float(vol.sum()) == 3.0 + 1.0 + 8.0  # the outside point is dropped
    vol.sum().backward()
    assert torch.equal(vals.grad[0, :, 0], torch.tensor([1.0, 1.0, 1.0, 0.0]))


def test_lifting_shapes_and_gradients():
    cfg = {"depth_bins": 6, "depth_min": 1.0, "depth_max": 7.0, "context_channels": 5, "mid_channels": 8}
    lift = Lifting(cfg, 12, GRID, 16)
    feats = torch.rand(1, 2, 12, 2, 4, requires_grad=True)
    k = torch.tensor([[[32.0, 0, 32], [0, 32, 16], [0, 0, 1]]]).expand(1, 2, 3, 3)
    c2e = torch.stack([cam_to_ego(0.0), cam_to_ego(math.pi)]).float()[None]
    vol, logits = lift(feats, k, c2e, (32, 64))
    assert vol.shape == (1, 5, 16, 16, 4) and logits.shape == (1, 2, 6, 2, 4)
    lidar = torch.zeros(1, 2, 32, 64)
    lidar[:, :, 16:, :] = 3.4
    loss = vol.square().mean() + depth_loss(logits, lidar, cfg, 16)
    loss.backward()
    assert _grads_ok(feats)


def test_lidar_depth_downsampling_takes_the_nearest_return():
    d = torch.zeros(1, 1, 4, 4)
    d[0, 0, 0, 0], d[0, 0, 1, 1], d[0, 0, 3, 3] = 5.0, 3.0, 7.0
    out = downsample_lidar_depth(d, 2)
    assert torch.equal(out[0, 0], torch.tensor([[3.0, 0.0], [0.0, 7.0]]))


def test_depth_loss_is_the_bin_cross_entropy():
    cfg = {"depth_bins": 4, "depth_min": 1.0, "depth_max": 5.0}
    logits = torch.zeros(1, 1, 4, 1, 1)
    logits[0, 0, 2] = 2.0
    lidar = torch.full((1, 1, 2, 2), 3.5)  # bin 2
    got = depth_loss(logits, lidar, cfg, 2)
    want = -torch.log_softmax(logits[0, 0, :, 0, 0], 0)[2]
    assert torch.allclose(got, want)


def test_depth_loss_cell_weights_are_a_weighted_mean():
    cfg = {"depth_bins": 4, "depth_min": 1.0, "depth_max": 5.0}
    logits = torch.randn(1, 1, 4, 1, 2)
    lidar = torch.zeros(1, 1, 2, 4)
    lidar[..., :2], lidar[..., 2:] = 1.5, 4.5   # cell 0 -> bin 0, cell 1 -> bin 3
    ce = -torch.log_softmax(logits[0, 0, :, 0], 0)
    c0, c1 = ce[0, 0], ce[3, 1]
    assert torch.allclose(depth_loss(logits, lidar, cfg, 2, torch.ones(1, 1, 1, 2)), depth_loss(logits, lidar, cfg, 2))
    w = torch.tensor([[[[1.0, 5.0]]]])
    assert torch.allclose(depth_loss(logits, lidar, cfg, 2, w), (c0 + 5 * c1) / 6)
    lidar[..., 2:] = 0.0   # no return: the weighted cell drops out
    assert torch.allclose(depth_loss(logits, lidar, cfg, 2, w), c0)


def test_oracle_depth_puts_cells_with_a_return_in_that_returns_bin():
    cfg = {"depth_bins": 4, "depth_min": 1.0, "depth_max": 5.0}
    prob = torch.rand(1, 2, 4, 1, 3).softmax(dim=2)
    lidar = torch.zeros(1, 2, 2, 6)
    lidar[0, 0, :, 0:2] = 3.5          # camera 0, cell 0 -> bin 2
    lidar[0, 0, 1, 3] = 1.2            # cell 1: one return -> bin 0
    lidar[0, 1, :, 4:6] = 9.0          # camera 1, cell 2: beyond depth_max, not a valid return
    got = oracle_depth_prob(prob, lidar, cfg, 2)
    assert torch.equal(got[0, 0, :, 0, 0], torch.tensor([0.0, 0.0, 1.0, 0.0]))
    assert torch.equal(got[0, 0, :, 0, 1], torch.tensor([1.0, 0.0, 0.0, 0.0]))
    # no return (camera 0's cell 2, camera 1's cells 0-1) or one out of range: the prediction stays
    assert torch.equal(got[0, 0, :, :, 2], prob[0, 0, :, :, 2]) and torch.equal(got[0, 1], prob[0, 1])


def test_lifting_with_oracle_depth_pools_the_context_at_the_lidar_depth():
    cfg = {"depth_bins": 6, "depth_min": 1.0, "depth_max": 7.0, "context_channels": 5, "mid_channels": 8}
    torch.manual_seed(0)
    plain = Lifting(cfg, 12, GRID, 16)
    oracle = Lifting({**cfg, "oracle_depth": True}, 12, GRID, 16)
    oracle.load_state_dict(plain.state_dict())
    plain.eval(), oracle.eval()
    feats = torch.rand(1, 1, 12, 2, 4, requires_grad=True)
    k = torch.tensor([[[32.0, 0, 32], [0, 32, 16], [0, 0, 1]]]).expand(1, 1, 3, 3)
    c2e = cam_to_ego(0.0).float()[None, None]
    lidar = torch.full((1, 1, 32, 64), 3.4)   # every cell has a return, in bin 2 (centre 3.5 m)
    vol, logits = oracle(feats, k, c2e, (32, 64), lidar)
    v_plain, l_plain = plain(feats, k, c2e, (32, 64), lidar)
    assert torch.allclose(logits, l_plain) and not torch.allclose(vol, v_plain)
    # the volume is the context pooled at the bin-2 points alone
    _, ctx = oracle.head(feats.flatten(0, 1))
    pts = unproject(feature_pixel_centres(2, 4, 16), oracle.depths[2:3], k, c2e)  # (1, 1, 1, 2, 4, 3)
    want = pool_frustum(ctx.permute(0, 2, 3, 1).reshape(1, 8, 5), pts.reshape(1, 8, 3), GRID)
    assert torch.allclose(vol, want, atol=1e-6)
    vol.square().sum().backward()
    assert _grads_ok(feats)   # the context still learns through the oracle lifting
    with pytest.raises(KeyError, match="lidar_depth"):
        oracle(feats, k, c2e, (32, 64))


def test_depth_layers_deepen_the_depth_branch_only():
    cfg = {"depth_bins": 6, "depth_min": 1.0, "depth_max": 7.0, "context_channels": 5, "mid_channels": 8}
    one, three = Lifting(cfg, 12, GRID, 16), Lifting({**cfg, "depth_layers": 3}, 12, GRID, 16)
    assert not any("depth_blocks" in k for k in one.state_dict())  # the shipped layout is unchanged
    assert len(three.head.depth_blocks) == 2
    assert [b.body[0].dilation for b in three.head.depth_blocks] == [(1, 1), (2, 2)]
    feats = torch.rand(1, 2, 12, 2, 4)
    k = torch.tensor([[[32.0, 0, 32], [0, 32, 16], [0, 0, 1]]]).expand(1, 2, 3, 3)
    c2e = torch.stack([cam_to_ego(0.0), cam_to_ego(math.pi)]).float()[None]
    three.load_state_dict({**three.state_dict(), **one.state_dict()})
    for b in three.head.depth_blocks:   # zero residuals: the blocks pass a ReLU'd input through
        torch.nn.init.zeros_(b.body[4].weight)
    one.eval(), three.eval()
    v1, l1 = one(feats, k, c2e, (32, 64))
    v3, l3 = three(feats, k, c2e, (32, 64))
    assert torch.allclose(v1, v3) and torch.allclose(l1, l3, atol=1e-6)   # the context is the same path
    with pytest.raises(ValueError, match="depth_layers"):
        Lifting({**cfg, "depth_layers": 0}, 12, GRID, 16)


def test_pyramid_levels_and_full_volume():
    cfg = {"blocks": [1, 2, 1], "channels": [4, 6, 8], "strides": [1, 2, 2], "out_channels": 10}
    pyr = Pyramid3D(3, cfg)
    x = torch.rand(1, 3, 16, 16, 4, requires_grad=True)
    levels, full = pyr(x)
    assert [tuple(l.shape) for l in levels] == [(1, 4, 16, 16, 4), (1, 6, 8, 8, 2), (1, 8, 4, 4, 1)]
    assert full.shape == (1, 10, 16, 16, 4)
    full.sum().backward()
    assert _grads_ok(x)


def test_strided_conv3d_leaves_cpu_bf16_autocast_only_where_onednn_is_wrong():
    """A strided conv3d whose innermost output is 1 runs in float32 under CPU bf16
    autocast (PyTorch issue 169688); a deeper input, or a stride-1 conv, stays in bf16."""
    torch.manual_seed(0)
    conv = StridedConv3d(4, 6, 3, 2, 1, bias=False)
    skip = StridedConv3d(4, 6, 1, 2, bias=False)
    flat = StridedConv3d(4, 6, 3, 1, 1, bias=False)
    thin, deep = torch.randn(1, 4, 4, 4, 2), torch.randn(1, 4, 4, 4, 4)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        a, b, c, d = conv(thin), conv(deep), skip(thin), flat(thin)
    assert a.shape[-1] == 1 and a.dtype == torch.float32
    assert c.shape[-1] == 1 and c.dtype == torch.float32
    assert b.shape[-1] == 2 and b.dtype == torch.bfloat16
    assert d.shape[-1] == 2 and d.dtype == torch.bfloat16
    torch.testing.assert_close(a, conv(thin), rtol=0, atol=0)  # the float32 convolution itself
    assert conv(thin).dtype == torch.float32  # no autocast: an ordinary Conv3d


def test_window_attention_with_one_window_is_full_attention():
    g = torch.Generator().manual_seed(0)
    attn = MultiHeadAttention(8, 2)
    x = torch.randn(2, 10, 8, generator=g)
    order = torch.stack([torch.randperm(10, generator=g) for _ in range(2)])
    full = attn(x, x, x)
    assert torch.allclose(window_attention(attn, x, order, window=16), full, atol=1e-6)
    # windows of 4 over 10 serialised tokens: [0:4], [4:8] and the last four [6:10],
    # whose first two tokens belong to the window before
    out = window_attention(attn, x, order, window=4)
    for win, own in ((slice(0, 4), slice(0, 4)), (slice(4, 8), slice(0, 4)), (slice(6, 10), slice(2, 4))):
        t = order[0, win]
        alone = attn(x[:1, t], x[:1, t], x[:1, t])[0]
        assert torch.allclose(out[0, t[own]], alone[own], atol=1e-6)


def _dense_band_reference(attn, x, order, window, pos=None):
    """Full attention over all K tokens with the mask |rank(i) - rank(j)| <= window // 2."""
    b, k, _ = x.shape
    rank = torch.empty_like(order)
    rank.scatter_(1, order, torch.arange(k).expand(b, -1))
    band = (rank[:, :, None] - rank[:, None, :]).abs() <= window // 2  # (B, K, K)
    qk = x if pos is None else x + pos
    return attn(qk, qk, x, attn_mask=band)


@pytest.mark.parametrize("k,window", [(37, 8), (40, 8), (12, 5), (9, 2), (6, 64), (7, 1)])
def test_sliding_window_attention_matches_a_dense_band_mask(k, window):
    g = torch.Generator().manual_seed(k * 100 + window)
    attn = MultiHeadAttention(8, 2).double()
    x = torch.randn(2, k, 8, generator=g, dtype=torch.float64)
    pos = torch.randn(2, k, 8, generator=g, dtype=torch.float64)
    order = torch.stack([torch.randperm(k, generator=g) for _ in range(2)])
    got = sliding_window_attention(attn, x, order, window, pos=pos)
    want = _dense_band_reference(attn, x, order, window, pos=pos)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    # and it is not the block scheme (except where the band covers everything or only the token)
    if 0 < window // 2 < k - 1:
        assert not torch.allclose(got, window_attention(attn, x, order, window, pos=pos))


def test_sliding_window_attention_gradients():
    g = torch.Generator().manual_seed(1)
    attn = MultiHeadAttention(4, 2).double()
    x = torch.randn(1, 11, 4, generator=g, dtype=torch.float64, requires_grad=True)
    order = torch.randperm(11, generator=g)[None]
    assert torch.autograd.gradcheck(lambda t: sliding_window_attention(attn, t, order, 4), (x,))
    out = sliding_window_attention(attn, x, order, 4)
    ref = _dense_band_reference(attn, x, order, 4)
    gx1, = torch.autograd.grad(out.square().sum(), x)
    gx2, = torch.autograd.grad(ref.square().sum(), x)
    torch.testing.assert_close(gx1, gx2, rtol=1e-10, atol=1e-10)


def test_gaussian_head_ranges_and_centre_at_start():
    head = GaussianHead(16, 5, 7, (0.1, 1.5), GRID)
    feats = torch.randn(2, 30, 16, requires_grad=True)
    c01 = torch.rand(2, 30, 3)
    g = head(feats, c01)
    assert g.means.shape == (2, 30, 3) and g.class_logits.shape == (2, 30, 5) and g.embeddings.shape == (2, 30, 7)
    assert bool((g.scales > 0.1).all() & (g.scales < 1.5).all())
    assert torch.allclose(g.rotations.norm(dim=-1), torch.ones(2, 30), atol=1e-5)
    assert bool((g.opacities > 0).all() & (g.opacities < 1).all())
    lo = torch.tensor(GRID.origin)
    hi = torch.tensor(GRID.upper)
    assert bool(((g.means >= lo) & (g.means <= hi)).all())
    (g.means.sum() + g.scales.sum() + g.opacities.sum() + g.embeddings.sum()).backward()
    assert _grads_ok(feats)
    with torch.no_grad():  # zero deltas put each centre on its query coordinate
        head.geometry.weight.zero_()
        head.geometry.bias[:3] = 0
        g0 = head(feats, c01)
    assert torch.allclose(g0.means, lo + c01 * (hi - lo), atol=1e-4)
    assert torch.allclose(torch.sigmoid(inverse_sigmoid(torch.tensor([0.2, 0.7]))), torch.tensor([0.2, 0.7]))


def test_priority_thinning_keeps_one_maximum_per_block():
    vol = torch.rand(1, 3, 4, 4, 2, generator=torch.Generator().manual_seed(0))
    p = feature_priority(vol)
    assert torch.isclose(p.max(), torch.tensor(1.0))
    t = thin_priority(p)
    blocks = t[0].reshape(2, 2, 2, 2, 1, 2).permute(0, 2, 4, 1, 3, 5).reshape(4, 8)
    pblocks = p[0].reshape(2, 2, 2, 2, 1, 2).permute(0, 2, 4, 1, 3, 5).reshape(4, 8)
    assert bool(((blocks > 0).sum(1) == 1).all())
    assert torch.equal(blocks.amax(1), pblocks.amax(1))


def test_sample_voxels_draws_distinct_positive_voxels():
    p = torch.zeros(4, 4, 2)
    p[1, 2, 1], p[3, 0, 0], p[0, 0, 1] = 1.0, 0.5, 0.2
    idx = sample_voxels(p, 3, torch.Generator().manual_seed(0))
    assert idx.shape == (3, 3)
    assert {tuple(r) for r in idx.tolist()} == {(1, 2, 1), (3, 0, 0), (0, 0, 1)}
    more = sample_voxels(p, 6, torch.Generator().manual_seed(0))
    assert len({tuple(r) for r in more.tolist()}) == 6


def test_sample_volume_reads_voxel_centres():
    vol = torch.arange(16 * 16 * 4, dtype=torch.float32).reshape(1, 1, 16, 16, 4)
    idx = torch.tensor([[3, 5, 1], [15, 0, 3]])
    p01 = (idx + 0.5) / torch.tensor([16.0, 16.0, 4.0])
    got = sample_volume(vol, p01[None])
    assert torch.allclose(got[0, :, 0], vol[0, 0, idx[:, 0], idx[:, 1], idx[:, 2]])


def test_sample_across_cameras_matches_the_dense_per_camera_mean():
    from sgetaichi.models.camera_geometry import sample_across_cameras, sample_image_features

    g = torch.Generator().manual_seed(0)
    feats = torch.randn(2, 2, 5, 4, 8, generator=g, requires_grad=True)
    k = torch.tensor([[32.0, 0, 64], [0, 32, 32], [0, 0, 1]]).expand(2, 2, 3, 3)
    c2e = torch.stack([cam_to_ego(0.0), cam_to_ego(math.pi)]).float().expand(2, 2, 4, 4)
    pts = (torch.rand(2, 50, 3, generator=g) - 0.5) * torch.tensor([16.0, 16.0, 2.0])
    got = sample_across_cameras(feats, pts, k, c2e, (64, 128))
    uv, z = project(pts, k, c2e)
    dense, valid = sample_image_features(feats, uv, z, (64, 128))
    want = dense.sum(1) / valid.sum(1).clamp_min(1)[..., None]
    assert 0 < int(valid.sum()) < valid.numel()
    assert torch.allclose(got, want, atol=1e-5)
    got.sum().backward()
    assert bool(torch.isfinite(feats.grad).all()) and float(feats.grad.abs().sum()) > 0


def test_neck_fuses_to_stride_8():
    neck = FPNNeck([8, 16, 32], 24)
    c3 = torch.rand(2, 8, 8, 12, requires_grad=True)
    c4 = torch.rand(2, 16, 4, 6, requires_grad=True)
    c5 = torch.rand(2, 32, 2, 3, requires_grad=True)
    out = neck([c3, c4, c5])
    assert out.shape == (2, 24, 8, 12)
    out.sum().backward()
    assert _grads_ok(c3, c4, c5)
