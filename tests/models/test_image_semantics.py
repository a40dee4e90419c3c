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
