import pytest
import torch

from sgetaichi.models.serialization import encode, hilbert_encode, morton_encode, serialize


def _cube(depth):
    n = 1 << depth
    return torch.stack(torch.meshgrid(*[torch.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)


@pytest.mark.parametrize("depth", [1, 2, 3, 5])
@pytest.mark.parametrize("curve", ["hilbert", "morton"])
def test_codes_are_a_bijection_on_the_cube(curve, depth):
    codes = encode(_cube(depth), curve, depth)
    assert torch.equal(codes.sort().values, torch.arange(1 << (3 * depth)))


@pytest.mark.parametrize("depth", [1, 2, 4, 6])
def test_consecutive_hilbert_codes_are_face_neighbours(depth):
    g = _cube(depth)
    ordered = g[hilbert_encode(g, depth).argsort()]
    steps = (ordered[1:] - ordered[:-1]).abs().sum(-1)
    assert bool((steps == 1).all())


def test_morton_is_local_within_blocks_but_jumps_between_them():
    g = _cube(3)
    ordered = g[morton_encode(g, 3).argsort()]
    steps = (ordered[1:] - ordered[:-1]).abs().sum(-1)
    # each aligned 2x2x2 block is visited in 8 consecutive codes
    blocks = (ordered // 2).reshape(-1, 8, 3)
    assert bool((blocks == blocks[:, :1]).all())
    assert int(steps.max()) > 1  # Z-order jumps (unlike Hilbert)


def test_depth_8_codes_cover_the_range_and_are_distinct():
    g = torch.Generator().manual_seed(0)
    pts = torch.randint(0, 256, (5000, 3), generator=g).unique(dim=0)
    codes = hilbert_encode(pts, 8)
    assert codes.unique().numel() == len(pts)
    assert int(codes.min()) >= 0 and int(codes.max()) < 1 << 24
    corner = hilbert_encode(torch.tensor([[0, 0, 0]]), 8)
    assert int(corner) == 0


def test_serialize_sorts_points_along_the_curve():
    g = torch.Generator().manual_seed(1)
    pts = torch.rand(2, 300, 3, generator=g)
    order = serialize(pts, "hilbert", 8)
    assert order.shape == (2, 300)
    assert torch.equal(order.sort(dim=1).values, torch.arange(300).expand(2, 300))
    q = (pts * 256).long().clamp_max(255)
    codes = hilbert_encode(q, 8).gather(1, order)
    assert bool((codes[:, 1:] >= codes[:, :-1]).all())


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="integer"):
        hilbert_encode(torch.zeros(3, 3), 4)
    with pytest.raises(ValueError, match="curve"):
        encode(torch.zeros(1, 3, dtype=torch.long), "peano", 4)
