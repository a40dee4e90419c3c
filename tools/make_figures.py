#!/usr/bin/env python
"""The paper's figures from a model's run over one scene, and optionally a rerun recording.

    python tools/make_figures.py configs/cpu_tiny_sge.yaml checkpoints/cpu_tiny_sge.pth \\
        --root data/synthetic_tiny --scene scene-0009 --out docs/figures \\
        --baseline configs/cpu_tiny.yaml checkpoints/cpu_tiny.pth --rerun out/scene-0009.rrd

Writes into ``--out``: ``gaussians_pca.png`` (the state's Gaussians in bird's-eye view coloured
by one PCA of their query features over all shown frames), ``opacity.png`` (splatted opacity
and centres by opacity: the shadows behind objects), ``trajectories.png`` (a sample of slot
centres over the frames they survive, in the first shown frame's ego frame, width = rho),
``occlusion_strip.png`` (ground truth | per-frame model | SGE where a region becomes occluded,
the hidden voxels outlined) and ``figures.json`` (inputs, chosen frames, hidden-voxel counts).
The row figures show ``--frames`` (else ``--num-frames`` frames ``--every`` apart from 0); the
strip shows ``--strip-frames``, else ``--frames``, else the ``--strip-len`` frames
(``--strip-step`` apart) with the most hidden voxels. ``--baseline`` adds the per-frame
model's row to the strip (it reads the frames of the first config's dataset). ``--rerun``
writes the whole scene to an .rrd file (cameras, GT and predicted occupancy, Gaussians,
tracked instances, on a ``frame`` timeline; open it with ``rerun FILE.rrd``); no viewer is
started. CHECKPOINT ``none`` draws a randomly initialised model (``--seed``). The work is
done by ``sgetaichi.visualize.make.make_figures``.
"""
from __future__ import annotations

import argparse

from sgetaichi import cli


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", help="YAML config of the SGE model")
    p.add_argument("checkpoint", help="its checkpoint (.pth), or 'none' for random weights")
    p.add_argument("overrides", nargs="*", help="key=value config overrides (both models)")
    p.add_argument("--root", help="dataset root (default: the config's data.root)")
    p.add_argument("--split", default="val", help="split holding the scene (default val)")
    p.add_argument("--scene", help="scene name (default: the split's first scene)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the PNGs and figures.json")
    p.add_argument("--frames", help="comma-separated scene frames of the row figures, e.g. 0,4,8,12")
    p.add_argument("--every", type=int, default=4, help="without --frames: one frame every N (default 4)")
    p.add_argument("--num-frames", type=int, default=4, help="without --frames: this many frames (default 4)")
    p.add_argument("--strip-frames", help="comma-separated frames of the occlusion strip")
    p.add_argument("--strip-len", type=int, default=4, help="frames in an automatic strip (default 4)")
    p.add_argument("--strip-step", type=int, default=1, help="frames between those of an automatic strip")
    p.add_argument("--strip-zoom", type=float, help="the strip's square view in metres (default: half the "
                   "grid, around the most hidden occupied voxels; 0: the whole grid)")
    p.add_argument("--baseline", nargs=2, metavar=("CONFIG", "CHECKPOINT"), help="the per-frame model")
    p.add_argument("--rerun", metavar="FILE.rrd", help="also write a rerun recording of the scene")
    p.add_argument("--trajectories", type=int, default=300, help="slots drawn in trajectories.png")
    p.add_argument("--seed", type=int, default=0, help="random weights (checkpoint none) and the slot sample")
    p.add_argument("--threads", type=int, help="torch threads (default: the config's train.num_threads)")
    p.add_argument("--ti-arch", choices=("cpu", "cuda", "auto"), default="auto", help="Taichi / torch device")
    cli.add_debug_flag(p)
    args = p.parse_intermixed_args(argv)
    cli.require_at_least(args, 1, "every", "num_frames", "strip_len", "strip_step", "trajectories")
    return args


def main(argv=None) -> int:
    import sys

    command = " ".join(["tools/make_figures.py"] + list(sys.argv[1:] if argv is None else argv))
    args = parse_args(argv)
    try:
        import matplotlib
    except ImportError:
        raise cli.CommandError("make_figures.py needs matplotlib: pip install -e '.[viz]'") from None
    matplotlib.use("Agg")
    if args.rerun:
        try:
            import rerun  # noqa: F401
        except ImportError as e:
            raise cli.CommandError(f"--rerun needs rerun-sdk (pip install -e '.[viz]'): {e}") from None
    from sgetaichi.training import launch

    ctx = launch.start(args.ti_arch)
    from sgetaichi.visualize.make import make_figures, parse_frames

    try:
        frames, strip = parse_frames(args.frames), parse_frames(args.strip_frames)
    except ValueError as e:
        raise cli.CommandError(str(e)) from None
    summary = make_figures(args.config, args.checkpoint, args.out, root=args.root, scene=args.scene,
                           split=args.split, overrides=args.overrides, frames=frames, every=args.every,
                           num_frames=args.num_frames, strip=strip, strip_len=args.strip_len,
                           strip_step=args.strip_step, strip_zoom=args.strip_zoom, baseline=args.baseline, rerun=args.rerun,
                           num_tracks=args.trajectories, seed=args.seed, device=ctx.device,
                           threads=args.threads, command=command)
    for key, path in summary["files"].items():
        print(f"wrote {key}: {path}")
    print(f"make_figures: scene {summary['scene']}, frames {summary['frames']}, strip {summary['strip_frames']}, "
          f"{summary['seconds']} s")
    return 0


if __name__ == "__main__":
    cli.run_main(main)
