import pytest
import torch

from engine import GaussianField, VoxelGrid
from engine.geometry import covariance, precision, quaternion_to_rotation, random_rotations


def test_occ3d_grid():
    g = VoxelGrid.occ3d()
    assert g.shape == (200, 200, 16) and g.voxel_size == pytest.approx(0.4)
    assert g.upper == pytest.approx((40.0, 40.0, 5.4))
    c = g.centers(torch.float64)
    assert c.shape == (200, 200, 16, 3)
    assert torch.allclose(c[0, 0, 0], torch.tensor([-39.8, -39.8, -0.8], dtype=torch.float64))
    assert torch.allclose(c[3, 5, 7], torch.tensor([-40 + 3.5 * 0.4, -40 + 5.5 * 0.4, -1 + 7.5 * 0.4], dtype=torch.float64))


def test_world_index_round_trip():
    g = VoxelGrid((-1.0, 2.0, 0.0), 0.5, (4, 6, 3))
    idx = torch.tensor([[0, 0, 0], [3, 5, 2], [1, 2, 1]])
    assert torch.equal(g.world_to_index(g.index_to_world(idx, torch.float64)), idx)
    assert g.contains_index(torch.tensor([[4, 0, 0], [-1, 0, 0], [3, 5, 2]])).tolist() == [False, False, True]
    assert g.flat_index(torch.tensor([1, 2, 1])).item() == (1 * 6 + 2) * 3 + 1


def test_from_range_matches_occ3d():
    assert VoxelGrid.from_range([-40, -40, -1, 40, 40, 5.4], 0.4) == VoxelGrid.occ3d()


@pytest.mark.parametrize("kw, exc, msg", [
    (dict(origin=(0, 0)), ValueError, "origin must have 3 values"),
    (dict(origin=5), TypeError, "origin must be a sequence"),
    (dict(origin=(0, "a", 0)), TypeError, "origin must be a sequence"),
    (dict(origin=(0, float("nan"), 0)), ValueError, "origin must be finite"),
    (dict(shape=(0, 1, 1)), ValueError, "shape must be 3 positive ints"),
    (dict(shape=(2.7, 2, 2)), ValueError, "shape must be 3 positive ints"),
    (dict(shape=5), TypeError, "shape must be a sequence"),
    (dict(voxel_size=0), ValueError, "voxel_size must be finite and positive"),
    (dict(voxel_size=float("inf")), ValueError, "voxel_size must be finite and positive"),
    (dict(voxel_size="a"), TypeError, "voxel_size must be a number"),
])
def test_bad_grid(kw, exc, msg):
    args = dict(origin=(0, 0, 0), voxel_size=1.0, shape=(2, 2, 2))
    args.update(kw)
    with pytest.raises(exc, match=msg):
        VoxelGrid(**args)


def test_grid_takes_integral_floats_and_numpy_style_ints():
    g = VoxelGrid(origin=torch.tensor([0.0, 1.0, 2.0]), voxel_size=torch.tensor(0.5), shape=(2.0, torch.tensor(3), 4))
    assert g.shape == (2, 3, 4) and all(type(v) is int for v in g.shape)
    assert g.origin == (0.0, 1.0, 2.0) and g.voxel_size == 0.5


def test_covariance_is_r_s_st_rt():
    g = torch.Generator().manual_seed(1)
    q = random_rotations(5, g, torch.float64)
    s = torch.rand(5, 3, generator=g, dtype=torch.float64) + 0.1
    r = quaternion_to_rotation(q)
    assert torch.allclose(r @ r.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(5, 3, 3), atol=1e-12)
    cov = covariance(s, q)
    assert torch.allclose(cov, r @ torch.diag_embed(s**2) @ r.transpose(1, 2))
    assert torch.allclose(precision(s, q) @ cov, torch.eye(3, dtype=torch.float64).expand(5, 3, 3), atol=1e-10)
    # quaternion normalisation happens inside
    assert torch.allclose(covariance(s, 3.0 * q), cov)


def _field_args(k=4, c=2, dtype=torch.float32):
    return dict(
        means=torch.zeros(k, 3, dtype=dtype), scales=torch.ones(k, 3, dtype=dtype),
        rotations=torch.tensor([1.0, 0, 0, 0], dtype=dtype).repeat(k, 1),
        opacities=torch.full((k,), 0.5, dtype=dtype), features=torch.ones(k, c, dtype=dtype),
    )


@pytest.mark.parametrize(
    "name, value, exc, msg",
    [
        ("means", torch.zeros(4, 2), ValueError, "means must have shape"),
        ("scales", torch.ones(3, 3), ValueError, "scales must have shape"),
        ("scales", -torch.ones(4, 3), ValueError, "scales must be strictly positive"),
        ("rotations", torch.zeros(4, 4), ValueError, "zero quaternion"),
        ("opacities", torch.full((4,), 1.5), ValueError, "opacities must lie"),
        ("opacities", torch.full((4,), float("nan")), ValueError, "opacities contains NaN"),
        ("features", torch.ones(4, 2, dtype=torch.float64), TypeError, "features has dtype"),
        ("features", torch.ones(4, 2, dtype=torch.int32), TypeError, "features must be float32"),
        ("means", [[0, 0, 0]] * 4, TypeError, "means must be a torch.Tensor"),
        ("features", torch.ones(4, 0), ValueError, "at least one channel"),
        ("means", torch.full((4, 3), float("inf")), ValueError, "means contains NaN or infinite"),
        ("scales", torch.full((4, 3), float("inf")), ValueError, "scales contains NaN or infinite"),
        ("rotations", torch.ones(4, 3), ValueError, "rotations must have shape"),
        ("rotations", torch.ones(4, 4, dtype=torch.float64), TypeError, "rotations has dtype"),
        ("opacities", torch.full((4, 1), 0.5), ValueError, "opacities must have shape"),
        ("features", torch.ones(3, 2), ValueError, "features must have shape"),
        ("features", torch.full((4, 2), float("-inf")), ValueError, "features contains NaN or infinite"),
        ("scales", torch.ones(4, 3, device="meta"), ValueError, "scales is on meta but the other inputs are on cpu"),
        ("opacities", torch.ones(4, device="meta"), ValueError, "opacities is on meta"),
    ],
)
def test_field_validation_names_argument(name, value, exc, msg):
    args = _field_args()
    args[name] = value
    with pytest.raises(exc, match=msg):
        GaussianField(**args)


def test_empty_field_is_valid():
    f = GaussianField(**_field_args(k=0))
    assert len(f) == 0 and f.num_channels == 2


def test_quaternions_are_w_x_y_z():
    """(cos t/2, 0, 0, sin t/2) turns x towards y by t about z; (cos t/2, sin t/2, 0, 0) turns y
    towards z about x. A field stretched along x and turned 90 degrees about z is long in y."""
    t = torch.tensor(0.7, dtype=torch.float64)
    c, s = torch.cos(t / 2), torch.sin(t / 2)
    rz = quaternion_to_rotation(torch.stack([c, 0 * c, 0 * c, s]))
    rx = quaternion_to_rotation(torch.stack([c, s, 0 * c, 0 * c]))
    torch.testing.assert_close(rz @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                               torch.stack([torch.cos(t), torch.sin(t), 0 * t]))
    torch.testing.assert_close(rx @ torch.tensor([0.0, 1, 0], dtype=torch.float64),
                               torch.stack([0 * t, torch.cos(t), torch.sin(t)]))
    q90 = torch.tensor([[2 ** -0.5, 0, 0, 2 ** -0.5]], dtype=torch.float64)
    cov = covariance(torch.tensor([[2.0, 0.5, 0.5]], dtype=torch.float64), q90)[0]
    torch.testing.assert_close(torch.diagonal(cov), torch.tensor([0.25, 4.0, 0.25], dtype=torch.float64))
