"""engine: a differentiable sparse Gaussian field on Taichi (CPU and CUDA) and torch.

The public API is small:

- :func:`init` once per process (``"cpu"``, ``"cuda"`` or ``"auto"``).
- :class:`VoxelGrid`: a dense voxel grid spec (origin, voxel size, shape).
- :class:`GaussianField`: K Gaussians; ``field.splat(grid)`` splats features
  into a voxel volume, ``field.render_depth(cameras)`` renders depth.

Every Taichi op has a plain torch reference (``backend="torch"``) computing the
same function; the engine knows nothing of networks, datasets or classes.
"""
from ._runtime import BackendUnavailableError, current_arch, init
from .field import GaussianField
from .cameras import Cameras
from .grid import VoxelGrid
from . import state
from .state import GaussianState

__all__ = ["init", "current_arch", "BackendUnavailableError", "VoxelGrid", "GaussianField", "Cameras", "state", "GaussianState"]
from . import losses
from .raster import render_depth

__all__ += ["losses", "render_depth"]
