"""The model's voxel grid against the dataset's, checked before any model is built or run.

A model configured for one grid (``model.grid``: ``pc_range`` [x0, y0, z0, x1, y1,
z1] metres and ``voxel_size`` metres) cannot score labels of another: without
this check the whole forward runs first and ends in a shape error of the loss.
"""
from __future__ import annotations

import functools
import math

from sgetaichi.config import ConfigError


def dataset_grid(dataset) -> dict | None:
    """The dataset's grid ``{"range": [6 floats] m, "voxel_size": m, "shape"?: [X, Y, Z]}``, or None.

    Looks at ``grid`` (a dict with "range" and "voxel_size", or an
    ``engine.VoxelGrid``) or ``grid_range`` + ``voxel_size`` on the dataset and on
    what it wraps (``frames``, ``dataset``, ``reader``).
    """
    todo, seen = [dataset], set()
    while todo:
        obj = todo.pop(0)
        if obj is None or id(obj) in seen or isinstance(obj, (list, tuple, dict)):
            continue
        seen.add(id(obj))
        grid = getattr(obj, "grid", None)
        if isinstance(grid, dict) and "range" in grid and "voxel_size" in grid:
            return {"range": [float(v) for v in grid["range"]], "voxel_size": float(grid["voxel_size"]),
                    **({"shape": [int(n) for n in grid["shape"]]} if grid.get("shape") is not None else {})}
        if grid is not None and hasattr(grid, "origin") and hasattr(grid, "upper"):
            return {"range": [*map(float, grid.origin), *map(float, grid.upper)],
                    "voxel_size": float(grid.voxel_size), "shape": [int(n) for n in grid.shape]}
        rng, vs = getattr(obj, "grid_range", None), getattr(obj, "voxel_size", None)
        if rng is not None and vs is not None:
            return {"range": [float(v) for v in rng], "voxel_size": float(vs)}
        todo += [getattr(obj, k, None) for k in ("frames", "dataset", "reader")]
    return None


def _shape(pc_range, voxel_size) -> list[int]:
    return [int(round((pc_range[d + 3] - pc_range[d]) / voxel_size)) for d in range(3)]


def _describe(pc_range, voxel_size, shape) -> str:
    return f"range {[round(v, 6) for v in pc_range]} m at {voxel_size:g} m ({'x'.join(map(str, shape))} voxels)"


def check_model_grid(model_cfg: dict, dataset, where: str = "the dataset") -> None:
    """ConfigError naming ``model.grid`` and both grids when they differ; nothing when either is unknown.

    Args:
        model_cfg: the config's ``model`` section (``grid.pc_range``, ``grid.voxel_size``).
        dataset: anything :func:`dataset_grid` finds a grid on.
        where: how the error names the dataset (e.g. its root and split).
    """
    grid = (model_cfg or {}).get("grid")
    have = dataset_grid(dataset)
    if not grid or have is None:
        return
    rng, vs = [float(v) for v in grid["pc_range"]], float(grid["voxel_size"])
    shape = _shape(rng, vs)
    have_shape = have.get("shape") or _shape(have["range"], have["voxel_size"])
    same = (all(math.isclose(a, b, abs_tol=1e-6) for a, b in zip(rng, have["range"]))
            and math.isclose(vs, have["voxel_size"], rel_tol=1e-9) and list(shape) == list(have_shape))
    if not same:
        fix = f"model.grid.pc_range=[{','.join(f'{v:g}' for v in have['range'])}] " \
              f"model.grid.voxel_size={have['voxel_size']:g}"
        raise ConfigError(f"model.grid ({_describe(rng, vs, shape)}) does not match the grid of {where} "
                          f"({_describe(have['range'], have['voxel_size'], have_shape)}); set {fix}")


def grid_checked(build_dataset, model_cfg: dict):
    """``build_dataset`` that checks each dataset it builds against ``model_cfg`` (same signature)."""

    @functools.wraps(build_dataset)
    def build(*args, **kwargs):
        ds = build_dataset(*args, **kwargs)
        where = " ".join(f"{k} {kwargs[k]}" for k in ("root", "split") if kwargs.get(k) is not None)
        check_model_grid(model_cfg, ds, f"the dataset ({where})" if where else "the dataset")
        return ds

    return build


def check_checkpoint_grid(ckpt: dict, model_cfg: dict, path) -> None:
    """ConfigError when the checkpoint was trained with another ``model.grid`` than ``model_cfg``'s.

    Reads the config saved in the checkpoint (nothing to check when it has none).
    """
    saved = ((ckpt.get("config") or {}).get("model") or {}).get("grid") if isinstance(ckpt, dict) else None
    grid = (model_cfg or {}).get("grid")
    if not saved or not grid:
        return
    a = [float(v) for v in saved["pc_range"]] + [float(saved["voxel_size"])]
    b = [float(v) for v in grid["pc_range"]] + [float(grid["voxel_size"])]
    if not all(math.isclose(x, y, abs_tol=1e-6) for x, y in zip(a, b)):
        raise ConfigError(f"checkpoint {path} was trained with model.grid "
                          f"({_describe(a[:6], a[6], _shape(a[:6], a[6]))}), the config gives "
                          f"({_describe(b[:6], b[6], _shape(b[:6], b[6]))})")
