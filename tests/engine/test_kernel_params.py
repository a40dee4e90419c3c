"""The splat kernels' packed parameters sit where their names say; kernel factories share one key form."""
import taichi as ti
import torch

from engine import VoxelGrid
from engine._runtime import ti_real
from engine.raster import _taichi as raster_ti
from engine.splat import _taichi as splat_ti


def test_packed_splat_parameters_follow_their_names():
    grid = VoxelGrid((-1.5, 2.0, 0.25), 0.4, (6, 10, 5))
    block = splat_ti.block_shape(grid.shape)
    g, dims = splat_ti.pack_params(grid, block, torch.float64, "cpu")
    assert g.dtype == torch.float64 and dims.dtype == torch.int64
    assert (float(g[splat_ti.G_OX]), float(g[splat_ti.G_OY]), float(g[splat_ti.G_OZ])) == (-1.5, 2.0, 0.25)
    assert float(g[splat_ti.G_VOXEL]) == 0.4
    assert float(g[splat_ti.G_LOG_E_MIN]) == splat_ti.LOG_E_MIN[torch.float64]
    assert len(g) == splat_ti.G_LOG_E_MIN + 1 and len(dims) == splat_ti.D_NBZ + 1
    assert tuple(int(dims[i]) for i in (splat_ti.D_X, splat_ti.D_Y, splat_ti.D_Z)) == (6, 10, 5)
    assert tuple(int(dims[i]) for i in (splat_ti.D_BX, splat_ti.D_BY, splat_ti.D_BZ)) == block
    counts = splat_ti.block_counts(grid.shape, block)
    assert tuple(int(dims[i]) for i in (splat_ti.D_NBX, splat_ti.D_NBY, splat_ti.D_NBZ)) == counts
    g32, _ = splat_ti.pack_params(grid, block, torch.float32, "cpu")
    assert g32.dtype == torch.float32 and float(g32[splat_ti.G_LOG_E_MIN]) == splat_ti.LOG_E_MIN[torch.float32]


def test_kernel_factories_are_keyed_by_taichi_real_then_serial():
    assert ti_real(torch.float64) == ti.f64 and ti_real(torch.float32) == ti.f32
    assert splat_ti._kernels(ti.f64) is splat_ti._kernels(ti_real(torch.float64))  # cached per key
    fwd, bwd = raster_ti._kernels(ti.f32, True)
    assert (fwd, bwd) == raster_ti._kernels(ti_real(torch.float32), True)
    assert raster_ti._kernels(ti.f32, False) != (fwd, bwd)  # the layouts are distinct kernels
