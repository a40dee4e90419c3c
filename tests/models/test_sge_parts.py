"""The streaming encoder's small parts: feature-aware EMC, its losses, the volume warp."""
import math

import numpy as np
import pytest
import torch

import engine
from sgetaichi.models.encoder_losses import (accuracy_target, consistency_loss, fov_loss, min_pool_depth)
from sgetaichi.models.motion_compensation import FeatureAwareEMC, motion_magnitudes
from sgetaichi.models.encoders.streaming import warp_volume


def _yaw(theta, t=(0.0, 0.0, 0.0)):
    m = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(theta), math.sin(theta)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    m[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return m


def test_motion_magnitudes_are_translation_norm_and_angle():
    mags = motion_magnitudes(_yaw(0.3, (3.0, 4.0, 0.0)))
    assert torch.allclose(mags, torch.tensor([5.0, 0.3], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(motion_magnitudes(torch.eye(4, dtype=torch.float64)), torch.zeros(2, dtype=torch.float64))


def test_feature_aware_emc_with_zero_update_is_identity_plus_gated_beta():
    torch.manual_seed(0)
    emc = FeatureAwareEMC(8).double()
    q, delta, motion = torch.randn(5, 8, dtype=torch.float64), torch.randn(5, 3, dtype=torch.float64), _yaw(0.2, (1, 0, 0))
    # initial FiLM: gamma's bias 1, beta's 0, gate 0 -> sigmoid 0.5
    assert float(emc.gate) == 0.0
    with torch.no_grad():
        for p in emc.upd.parameters():
            p.zero_()
    gamma, beta = emc.film(motion, torch.float64)
    out = emc(q, delta, motion)
    assert torch.allclose(out, q + 0.5 * beta, atol=1e-12)
    # a closed gate is the identity whatever the MLPs
    torch.manual_seed(1)
    emc2 = FeatureAwareEMC(8).double()
    with torch.no_grad():
        emc2.gate.fill_(-1e4)
    assert torch.allclose(emc2(q, delta, motion), q, atol=1e-12)
    # at init (all weights std 0.1) beta is exactly 0 when the motion is zero (zero input, zero biases)
    torch.manual_seed(2)
    emc3 = FeatureAwareEMC(8).double()
    g0, b0 = emc3.film(torch.eye(4, dtype=torch.float64), torch.float64)
    assert torch.equal(b0, torch.zeros(8, dtype=torch.float64)) and torch.equal(g0, torch.ones(8, dtype=torch.float64))


def test_feature_aware_emc_update_depends_on_displacement_and_has_gradients():
    torch.manual_seed(0)
    emc = FeatureAwareEMC(8)
    q = torch.randn(4, 8)
    a = emc(q, torch.zeros(4, 3), _yaw(0.1))
    b = emc(q, torch.ones(4, 3), _yaw(0.1))
    assert not torch.allclose(a, b)
    b.sum().backward()
    assert all(p.grad is not None and bool(torch.isfinite(p.grad).all()) for p in emc.parameters())
    assert float(emc.gate.grad.abs()) > 0


def test_min_pool_depth_keeps_the_nearest_return_per_cell():
    d = torch.zeros(1, 4, 8)
    d[0, 0, 0], d[0, 1, 1], d[0, 3, 7] = 5.0, 3.0, 9.0
    out = min_pool_depth(d, (2, 4))
    want = torch.zeros(1, 2, 4)
    want[0, 0, 0], want[0, 1, 3] = 3.0, 9.0
    assert torch.equal(out, want)


def test_fov_loss_counts_only_fresh_gaussians_outside_the_cameras():
    alpha = torch.tensor([0.5, 0.8, 0.2, 0.9], requires_grad=True)
    fov = torch.tensor([True, False, False, True])
    fresh = torch.tensor([False, True, True, True])
    loss = fov_loss(alpha, fov, fresh)
    assert abs(float(loss) - (0.8 + 0.2 + 0.0) / 3) < 1e-7
    loss.backward()
    assert torch.allclose(alpha.grad, torch.tensor([0.0, 1 / 3, 1 / 3, 0.0]))
    assert float(fov_loss(alpha, fov, torch.zeros(4, dtype=torch.bool))) == 0.0


def test_consistency_loss_is_zero_for_identical_decodings_and_grows_with_change():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(6, 4, generator=g)
    cur = {"opacities": torch.rand(6, generator=g), "means": torch.randn(6, 3, generator=g),
           "scales": torch.rand(6, 3, generator=g), "rotations": q / q.norm(dim=-1, keepdim=True),
           "class_logits": torch.randn(6, 5, generator=g)}
    assert float(consistency_loss(cur, {k: v.clone() for k, v in cur.items()})) < 1e-6
    flipped = dict(cur, rotations=-cur["rotations"])   # the same rotations
    assert float(consistency_loss(flipped, cur)) < 1e-6
    turned = dict(cur, rotations=torch.tensor([[0.0, 0.0, 0.0, 1.0]]).expand(6, 4))
    assert float(consistency_loss(turned, dict(cur, rotations=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(6, 4)))) \
        == pytest.approx(1.0, abs=1e-5)   # 180 degrees apart: 1 - |<q, q'>| = 1
    moved = dict(cur, means=cur["means"] + torch.tensor([1.0, 0.0, 0.0]))
    assert abs(float(consistency_loss(moved, cur)) - 1.0) < 1e-5   # mean squared centre shift of 1 m


def test_accuracy_target_marks_right_wrong_and_ignored_gaussians():
    grid = engine.VoxelGrid.from_range([0, 0, 0, 4, 4, 2], 1.0)
    sem = torch.full((4, 4, 2), 3)      # free = index 3
    sem[1, 1, 0], sem[2, 2, 0] = 0, 1
    valid = torch.ones(4, 4, 2, dtype=torch.bool)
    valid[2, 2, 0] = False
    means = torch.tensor([[1.5, 1.5, 0.5], [1.5, 1.5, 0.5], [3.5, 3.5, 1.5], [2.5, 2.5, 0.5], [9.0, 0.5, 0.5]])
    classes = torch.tensor([0, 1, 0, 1, 0])
    t, w = accuracy_target(means, classes, sem, grid, valid, free_index=3)
    assert t.tolist() == [1.0, 0.0, 0.0, 1.0, 0.0]
    assert w.tolist() == [1.0, 1.0, 1.0, 0.0, 0.0]   # hidden by the camera mask; outside the grid


def test_warp_volume_moves_a_voxel_by_the_ego_motion():
    grid = engine.VoxelGrid.from_range([-4, -4, 0, 4, 4, 1], 1.0)   # 8 x 8 x 1
    vol = torch.zeros(8, 8, 1, dtype=torch.float64)
    vol[5, 4, 0] = 1.0                      # centre (1.5, 0.5, 0.5) in the previous ego frame
    # the ego moves 1 m forward: the voxel is 1 m closer, at x = 0.5 (index 4)
    forward = torch.linalg.inv(_yaw(0.0, (1.0, 0.0, 0.0)))
    out = warp_volume(vol, forward, grid)
    assert torch.allclose(out[4, 4, 0], torch.tensor(1.0, dtype=torch.float64)) and float(out.sum()) == pytest.approx(1.0)
    # a 90-degree turn to the left: a point ahead ends up on the right (y < 0)
    out = warp_volume(vol, torch.linalg.inv(_yaw(math.pi / 2)), grid)
    ix = np.unravel_index(int(out.argmax()), out.shape)
    assert tuple(int(i) for i in ix) == (4, 2, 0)
    assert torch.equal(warp_volume(vol, torch.eye(4, dtype=torch.float64), grid), vol)


def test_pruning_region_is_the_papers_box_for_the_occ3d_grid():
    box = engine.state.pruning_region(engine.VoxelGrid.occ3d(), 1.0, 1.0)
    assert box.flatten().tolist() == pytest.approx([-41, -41, -2, 41, 41, 6.4])
