"""engine: a differentiable sparse Gaussian field on Taichi (CPU and CUDA) and torch.

The public API is small:

- :func:`init` once per process (``"cpu"``, ``"cuda"`` or ``"auto"``);
  :func:`ensure_init` for code that needs the runtime whoever set it up.
- :class:`VoxelGrid`: a dense voxel grid spec (origin, voxel size, shape).
- :class:`GaussianField`: K Gaussians; ``field.splat(grid)`` splats features
  into a voxel volume, ``field.render_depth(cameras)`` renders depth and alpha.
- :class:`Cameras`: pinhole cameras (OpenCV axes) for rendering and FoV tests.
- :mod:`engine.state` and :class:`GaussianState`: the fixed-budget Gaussian
  state (propagation, confidence, survivor selection, sampling of new slots).
- :mod:`engine.losses`: the depth loss and sparse LiDAR depth maps.
- :mod:`engine.export`: .ply files of voxel volumes and Gaussian fields (open3d).

Every Taichi op has a plain torch reference (``backend="torch"``) computing the
same function; the engine knows nothing of networks, datasets or classes.
"""
from ._runtime import BackendUnavailableError, current_arch, ensure_init, init
from .cameras import Cameras
from .field import GaussianField
from .grid import VoxelGrid
from .raster import render_depth
from .splat import splat
from . import export, losses, state  # export imports open3d only when it writes a file
from .state import GaussianState

__all__ = ["init", "ensure_init", "current_arch", "BackendUnavailableError", "VoxelGrid", "GaussianField", "Cameras",
           "splat", "render_depth", "export", "losses", "state", "GaussianState"]
