"""An engine demo (the main job before the model existed): random Gaussians splatted, timed, exported.

Builds a random Gaussian field on the Occ3D grid (200 x 200 x 16, 0.4 m), splats
it into a voxel feature volume (timed), and writes for inspection:

- ``voxels.ply``: voxels with occupancy above a threshold, coloured by a PCA of
  their features (open3d);
- ``gaussians.ply``: the Gaussian centres; ``ellipsoids.ply``: 2-sigma meshes of
  a subset (open3d);
- ``bev.png``: a bird's-eye picture (x up, y left, as seen from above), PCA colour
  of the features at the highest occupied voxel of each column (opencv);
- ``summary.json``: sizes and timings.

    python tools/engine_demo.py                 # into out/engine_demo
    python tools/engine_demo.py --small --out /tmp/qs
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # no [Taichi] start-up lines (sgetaichi.cli)
os.environ.setdefault("TI_LOG_LEVEL", "warn")
# Idle OpenMP workers of torch spin by default and starve Taichi's threads between the
# GEMMs and the kernels of one splat (measured: ~1.5x CPU time); must be set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

import engine  # noqa: E402
from engine import VoxelGrid  # noqa: E402
from engine.demo import random_field  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="out/engine_demo", help="output folder (default: out/engine_demo)")
    p.add_argument("--gaussians", type=int, default=4096, help="number of Gaussians K (default 4096)")
    p.add_argument("--channels", type=int, default=32, help="feature channels C (default 32)")
    p.add_argument("--mode", default="probabilistic", choices=("probabilistic", "sum"))
    p.add_argument("--threshold", type=float, default=0.5, help="occupancy threshold for voxels.ply")
    p.add_argument("--ellipsoids", type=int, default=300, help="how many Gaussians get ellipsoid meshes")
    p.add_argument("--arch", default="cpu", choices=("cpu", "cuda", "auto"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--small", action="store_true", help="a 50 x 50 x 8 grid and 256 Gaussians (for tests)")
    p.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    return p.parse_args(argv)


def bev_image(features: torch.Tensor, occupancy: torch.Tensor, threshold: float) -> np.ndarray:
    """(X, Y, 3) uint8 BGR: PCA colour of the highest voxel above ``threshold`` per column, black where none."""
    from engine.export import pca_colors

    occ = occupancy.detach().cpu()
    above = occ > threshold
    z = torch.arange(occ.shape[2])
    top = torch.where(above, z, -1).max(dim=2).values  # (X, Y)
    has = top >= 0
    img = np.zeros((*occ.shape[:2], 3), dtype=np.uint8)
    if has.any():
        f = features.detach().cpu()[has.nonzero(as_tuple=True) + (top[has],)]
        shade = 0.4 + 0.6 * (top[has].float() + 1) / occ.shape[2]  # higher columns brighter
        rgb = pca_colors(f.double()) * shade[:, None].numpy()
        img[has.numpy()] = (rgb[:, ::-1] * 255).astype(np.uint8)
    # Seen from above with x forward up the picture and y left to the left: rows -x, columns -y.
    return img[::-1, ::-1].copy()


def main(argv=None) -> dict:
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    arch = engine.init(args.arch)
    if args.small:
        grid = VoxelGrid((-10.0, -10.0, -1.0), 0.4, (50, 50, 8))
        k = min(args.gaussians, 256)
    else:
        grid, k = VoxelGrid.occ3d(), args.gaussians
    device = torch.device("cuda" if arch == "cuda" else "cpu")
    print(f"[engine_demo] engine on {arch}; grid {grid.shape} at {grid.voxel_size} m; "
          f"{k} Gaussians x {args.channels} channels, mode {args.mode}", flush=True)
    field = random_field(grid, k, args.channels, torch.Generator().manual_seed(args.seed), device=device)

    print("[engine_demo] splatting (the first call compiles the kernels; cached on disk afterwards) ...", flush=True)
    t0 = time.perf_counter()
    feats, occ = field.splat(grid, mode=args.mode)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    feats, occ = field.splat(grid, mode=args.mode)
    t_splat = time.perf_counter() - t0
    print(f"[engine_demo] splat: first call {t_first:.2f} s, second call {t_splat:.3f} s; "
          f"features {tuple(feats.shape)}, occupancy in [{occ.min():.3f}, {occ.max():.3f}]", flush=True)

    from engine.export import export_field, export_voxels

    import cv2

    print("[engine_demo] writing exports ...", flush=True)
    paths = {"voxels": out / "voxels.ply", "gaussians": out / "gaussians.ply",
             "ellipsoids": out / "ellipsoids.ply", "bev": out / "bev.png", "summary": out / "summary.json"}
    n_vox = export_voxels(paths["voxels"], grid, occupancy=occ, features=feats, threshold=args.threshold)
    export_field(paths["gaussians"], field)
    n_ell = min(args.ellipsoids, k)
    sub = torch.randperm(k, generator=torch.Generator().manual_seed(args.seed + 1))[:n_ell]
    from engine.export import export_gaussians

    export_gaussians(paths["ellipsoids"], field.means[sub], field.scales[sub], field.rotations[sub],
                     features=field.features[sub], ellipsoids=True)
    img = bev_image(feats, occ, args.threshold)
    scale = max(1, 600 // max(img.shape[:2]))
    img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    if not cv2.imwrite(str(paths["bev"]), img):
        raise OSError(f"could not write {paths['bev']}")
    summary = {"arch": arch, "grid_shape": list(grid.shape), "voxel_size": grid.voxel_size, "gaussians": k,
               "channels": args.channels, "mode": args.mode, "splat_first_s": t_first, "splat_s": t_splat,
               "voxels_above_threshold": n_vox, "ellipsoids": n_ell, "total_s": time.perf_counter() - t_start}
    paths["summary"].write_text(json.dumps(summary, indent=2))
    for name, p in paths.items():
        print(f"[engine_demo] {name:10s} -> {p}")
    print(f"[engine_demo] done in {summary['total_s']:.1f} s", flush=True)
    return {"paths": paths, "summary": summary}


if __name__ == "__main__":
    from sgetaichi import cli

    cli.run_main(main)
