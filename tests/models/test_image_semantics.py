"""The auxiliary 2D semantic loss: targets from LiDAR depth looked up in the voxel labels."""
import engine
import torch

from sgetaichi.models.image_semantics import IGNORE, image_semantic_loss, pixel_class_targets

FREE = 5


def _scene():
    """A 1 m grid x in [0, 10), y, z in [-4, 4); a forward-looking camera at the origin; voxels
    x = 6 (the wall behind, class 2) and a 'car' (class 1) at x = 4 in front of its upper half."""
    grid = engine.VoxelGrid.from_range([0.0, -4.0, -4.0, 10.0, 4.0, 4.0], 1.0)
    sem = torch.full((1, *grid.shape), FREE, dtype=torch.long)
    sem[0, 6] = 2
    sem[0, 4, :, 4:] = 1          # z in [0, 4): above the camera
    k = torch.tensor([[8.0, 0, 4.0], [0, 8.0, 4.0], [0, 0, 1]]).view(1, 1, 3, 3)   # 8 x 8 image
    c2e = torch.eye(4)
    c2e[:3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])   # camera z -> ego x, y down -> ego -z
    return grid, sem, k, c2e.view(1, 1, 4, 4)


def test_targets_take_the_class_of_the_voxel_behind_each_return():
    grid, sem, k, c2e = _scene()
    depth = torch.zeros(1, 1, 8, 8)
    depth[0, 0, :4] = 4.0         # upper rows hit the car's face at x = 4
    depth[0, 0, 4:] = 6.0         # lower rows hit the wall at x = 6
    depth[0, 0, :, 0] = 0.0       # a column without returns
    t = pixel_class_targets(depth, sem, k, c2e, grid, FREE, stride=1)
    assert t.shape == (1, 1, 8, 8)
    assert (t[0, 0, :4, 1:] == 1).all() and (t[0, 0, 4:, 1:] == 2).all()
    assert (t[0, 0, :, 0] == IGNORE).all()
    # a return in free space is not a target
    depth[0, 0, 5, 3] = 2.0
    assert pixel_class_targets(depth, sem, k, c2e, grid, FREE, stride=1)[0, 0, 5, 3] == IGNORE


def test_a_cell_takes_its_nearest_return():
    grid, sem, k, c2e = _scene()
    depth = torch.zeros(1, 1, 8, 8)
    depth[0, 0, 4:, 4:] = 6.0      # the wall ...
    depth[0, 0, 5, 5] = 4.0        # ... and a nearer return in the lower half: free space
    depth[0, 0, 2, 6] = 4.0        # upper half: the car, nearer than the wall returns beside it
    depth[0, 0, 3, 7] = 6.0
    t = pixel_class_targets(depth, sem, k, c2e, grid, FREE, stride=4)
    assert t.shape == (1, 1, 2, 2)
    assert t[0, 0, 0, 1] == 1      # car beats wall
    assert t[0, 0, 1, 1] == 2      # the free-space return at 4 m (lower half) is ignored, the wall remains
    assert t[0, 0, 0, 0] == IGNORE and t[0, 0, 1, 0] == IGNORE


def _dense_targets(lidar_depth, sem_index, intrinsics, cam_to_ego, grid, free_index, stride):
    """The targets computed for every pixel, returns or not (the formula before only the returns were
    unprojected): the reference the sparse version must equal."""
    b, n, hh, ww = lidar_depth.shape
    v, u = torch.meshgrid(torch.arange(hh, dtype=torch.float64) + 0.5, torch.arange(ww, dtype=torch.float64) + 0.5,
                          indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1)
    rays = torch.einsum("bnij,hwj->bnhwi", torch.linalg.inv(intrinsics.double()), pix)
    depth = lidar_depth.double()
    cam = rays * (depth + 0.5 * float(grid.voxel_size) / rays.norm(dim=-1))[..., None]
    c2e = cam_to_ego.double()
    ego = torch.einsum("bnij,bnhwj->bnhwi", c2e[..., :3, :3], cam) + c2e[:, :, None, None, :3, 3]
    idx = grid.world_to_index(ego.reshape(-1, 3)).reshape(b, n, hh, ww, 3)
    inside = grid.contains_index(idx.reshape(-1, 3)).reshape(b, n, hh, ww) & (depth > 0)
    idx = torch.minimum(idx.clamp_min(0), torch.tensor(sem_index.shape[1:]) - 1)
    bi = torch.arange(b).view(b, 1, 1, 1).expand(b, n, hh, ww)
    label = sem_index[bi, idx[..., 0], idx[..., 1], idx[..., 2]]
    label = torch.where(inside & (label != free_index), label, torch.full_like(label, IGNORE))
    h, w = hh // stride, ww // stride
    d = torch.where(label != IGNORE, depth, torch.full_like(depth, float("inf")))
    d = d[..., :h * stride, :w * stride].reshape(b, n, h, stride, w, stride).permute(0, 1, 2, 4, 3, 5).reshape(b, n, h, w, -1)
    lab = label[..., :h * stride, :w * stride].reshape(b, n, h, stride, w, stride).permute(0, 1, 2, 4, 3, 5)
    lab = lab.reshape(b, n, h, w, -1)
    near = d.argmin(dim=-1, keepdim=True)
    out = lab.gather(-1, near).squeeze(-1)
    return torch.where(torch.isfinite(d.gather(-1, near).squeeze(-1)), out, torch.full_like(out, IGNORE))


def test_targets_from_the_returns_alone_equal_the_dense_formula():
    g = torch.Generator().manual_seed(3)
    grid = engine.VoxelGrid.from_range([-8.0, -8.0, -2.0, 8.0, 8.0, 2.0], 0.5)
    sem = torch.randint(0, FREE + 1, (2, *grid.shape), generator=g)
    k = torch.tensor([[10.0, 0, 12.0], [0, 10.0, 8.0], [0, 0, 1]]).expand(2, 3, 3, 3).clone()
    k[1, 2, 0, 0] = 13.0
    c2e = torch.eye(4).repeat(2, 3, 1, 1)
    yaw = torch.tensor([0.0, 2.1, -2.1])
    for c in range(3):   # cameras looking out at three yaws, 1.2 m up
        cy, sy = float(torch.cos(yaw[c])), float(torch.sin(yaw[c]))
        fwd, left = torch.tensor([cy, sy, 0.0]), torch.tensor([-sy, cy, 0.0])
        c2e[:, c, :3, :3] = torch.stack([-left, torch.tensor([0.0, 0, -1]), fwd], dim=1)
        c2e[:, c, :3, 3] = torch.tensor([0.1 * c, 0.0, 1.2])
    depth = torch.rand(2, 3, 16, 24, generator=g) * 12.0
    depth[torch.rand(depth.shape, generator=g) < 0.8] = 0.0       # sparse returns, as LiDAR gives
    depth[0, 1, 3, 4] = float("nan")
    depth[1, 2, 5, 6] = -1.0
    for stride in (1, 4, 8):
        want = _dense_targets(depth, sem, k, c2e, grid, FREE, stride)
        got = pixel_class_targets(depth, sem, k, c2e, grid, FREE, stride)
        assert (want != IGNORE).sum() > 10
        assert torch.equal(got, want), stride


def test_loss_ignores_cells_without_target_and_weights_classes():
    logits = torch.randn(1, 2, 3, 2, 2, requires_grad=True)
    t = torch.full((1, 2, 2, 2), IGNORE)
    assert float(image_semantic_loss(logits, t).detach()) == 0.0
    t[0, 0, 0, 0], t[0, 1, 1, 1] = 0, 2
    flat = logits.permute(0, 1, 3, 4, 2)
    ce = torch.nn.functional.cross_entropy(torch.stack([flat[0, 0, 0, 0], flat[0, 1, 1, 1]]), torch.tensor([0, 2]),
                                           reduction="none")
    assert torch.allclose(image_semantic_loss(logits, t), ce.mean())
    w = torch.tensor([1.0, 1.0, 3.0])
    assert torch.allclose(image_semantic_loss(logits, t, w), (ce[0] + 3 * ce[1]) / 4)
    image_semantic_loss(logits, t, w).backward()
    assert logits.grad[0, 0, :, 0, 0].abs().sum() > 0 and logits.grad[0, 0, :, 1, 0].abs().sum() == 0
