"""Benchmark the occupancy model on this machine: time and peak memory per stage.

Runs (1) a paper-scale config forward at batch 1 (nuScenes: VoVNetV2-99, 6 cameras
at 800x320, 200x200x16 grid) and (2) the CPU-scale config (``presets.CPU_TINY``)
forward+backward, on random inputs with a realistic camera rig. Prints a table
and writes JSON.

    python tools/bench_model.py --json bench_model.json
    python tools/bench_model.py --skip-paper            # CPU config only
    python tools/bench_model.py --paper-fine-queries 2048  # cap the paper run

Wall and CPU (process) seconds are both given: on a machine shared with other
jobs, wall time inflates; CPU seconds / threads is closer to an idle machine's
wall time. The load average at the start is recorded in the JSON.

Peak memory is the growth of the process's resident set (ru_maxrss) over the
stage; ru_maxrss never decreases, so a stage that stays below an earlier peak
reads 0: read the column as "new peak", and the first run's stages as exact.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import os
import resource
import time

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # no [Taichi] start-up lines (sgetaichi.cli)
os.environ.setdefault("TI_LOG_LEVEL", "warn")

import engine  # noqa: E402  (before torch: it sets torch's OpenMP wait policy, see engine._runtime)
import torch  # noqa: E402
from sgetaichi import provenance  # noqa: E402
from sgetaichi.classes import OCC3D_NUSCENES  # noqa: E402
from sgetaichi.models import CPU_TINY, build_model, merge, DEFAULTS  # noqa: E402
from sgetaichi.models.encoders import FrameInputs  # noqa: E402
from sgetaichi.models.frame_batch import frame_cameras  # noqa: E402
from sgetaichi.models.splat_fusion import splat_gaussians  # noqa: E402
from sgetaichi.data.synthetic import get_preset  # noqa: E402

# CPU_TINY's images: the tiny world's (width, height)
CPU_W, CPU_H = get_preset("tiny").image_size


def rig(n: int, height: float = 1.6) -> torch.Tensor:
    """(n, 4, 4) cameras at the ego origin, spread evenly in yaw, OpenCV axes."""
    base = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    out = []
    for i in range(n):
        a = 2 * math.pi * i / n
        rz = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]], dtype=torch.float64)
        m = torch.eye(4, dtype=torch.float64)
        m[:3, :3] = rz @ base
        m[2, 3] = height
        out.append(m)
    return torch.stack(out)


def random_batch(cfg: dict, b: int, n: int, h: int, w: int, table, seed: int = 0) -> dict:
    """A batch of random images and labels on the config's grid with a plausible rig."""
    g = torch.Generator().manual_seed(seed)
    grid = engine.VoxelGrid.from_range(cfg["grid"]["pc_range"], cfg["grid"]["voxel_size"])
    k = torch.tensor([[w * 0.6, 0, w / 2], [0, w * 0.6, h / 2], [0, 0, 1.0]])
    sem = torch.randint(0, table.num_classes, (b, *grid.shape), generator=g)
    sem = torch.where(torch.rand(sem.shape, generator=g) < 0.8, table.free_class, sem)
    inst = torch.where(torch.isin(sem, torch.tensor(table.thing_classes)),
                       torch.randint(1, 20, sem.shape, generator=g), 0)
    depth = torch.where(torch.rand(b, n, h, w, generator=g) < 0.05, torch.rand(b, n, h, w, generator=g) * 40 + 2, 0)
    return {"images": torch.rand(b, n, 3, h, w, generator=g), "intrinsics": k.expand(b, n, 3, 3).clone(),
            "cam_to_ego": rig(n).float().expand(b, n, 4, 4).clone(),
            "ego_motion": torch.eye(4, dtype=torch.float64).expand(b, 4, 4).clone(),
            "is_first": torch.ones(b, dtype=torch.bool), "lidar_depth": depth, "semantics": sem, "instances": inst,
            "mask_camera": torch.ones(sem.shape, dtype=torch.bool)}


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class Stages:
    """Times and peak-RSS growth of named stages."""

    def __init__(self, verbose: bool = False):
        self.rows = []
        self.verbose = verbose

    def run(self, name, fn, *args):
        m0, t0, c0 = rss_mb(), time.perf_counter(), time.process_time()
        out = fn(*args)
        row = {"stage": name, "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0,
               "peak_rss_growth_mb": rss_mb() - m0}
        self.rows.append(row)
        if self.verbose:
            print(f"  {name}: {row['seconds']:.2f} s", flush=True)
        return out


def staged_forward(model, batch, st: Stages):
    """The model's forward split into the benchmark's stages (same calls as OccupancyModel.forward)."""
    hw = tuple(batch["images"].shape[-2:])
    intr, c2e = batch["intrinsics"].float(), batch["cam_to_ego"].float()
    feats = st.run("backbone+neck", model.image_features, batch["images"])
    volume, _ = st.run("lifting", model.lifting, feats, intr, c2e, hw)
    levels, full = st.run("pyramid", model.pyramid, volume)

    def encode():
        img = model.encoder_tokens(feats, intr, c2e, hw, model.stride, model.grid)
        cams = frame_cameras(batch["intrinsics"], batch["cam_to_ego"], hw)
        return model.encoder(FrameInputs(levels, full, img, batch["is_first"], batch["ego_motion"], cams,
                                         model.grid), None)

    gaussians = st.run("gaussian_encoder", encode).gaussians
    embed, probs, occ = st.run("splatting", splat_gaussians, gaussians, model.grid, model.cfg["splat"])

    def decode():
        vox = model.fusion(full, embed, occ)
        img = model.decoder_tokens(feats, intr, c2e, hw, model.stride, model.grid)
        return model.decoder(vox, img, model.decoder.initial_instance_queries(feats.shape[0]))

    st.run("fusion+decoder", decode)


def bench_paper(args) -> dict:
    cfg = merge(DEFAULTS, {"backbone": {"type": args.paper_backbone},
                           "encoder": {"fine": {"num_queries": args.paper_fine_queries}},
                           "splat": {"backend": args.backend}})
    model = build_model(cfg, OCC3D_NUSCENES).eval()
    batch = random_batch(cfg, 1, 6, 320, 800, OCC3D_NUSCENES)
    st = Stages(verbose=True)
    with torch.no_grad():
        t0, c0 = time.perf_counter(), time.process_time()
        staged_forward(model, batch, st)
        total, total_cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"total_cpu_seconds": total_cpu, "config": "paper nuScenes (%s, 6 x 800x320, 200x200x16, %d fine queries)"
                      % (args.paper_backbone, args.paper_fine_queries),
            "stages": st.rows, "total_seconds": total, "peak_rss_mb": rss_mb()}


def bench_cpu(args) -> dict:
    cfg = merge(DEFAULTS, copy.deepcopy(CPU_TINY))
    cfg["splat"]["backend"] = args.backend
    model = build_model(cfg, OCC3D_NUSCENES).train()
    batch = random_batch(cfg, 1, args.cpu_cams, CPU_H, CPU_W, OCC3D_NUSCENES)
    # warm-up (Taichi compiles), then timed steps
    out, state = model(batch)
    model.losses(out, batch, state)[0]["loss"].backward()
    times = []
    st = None
    for _ in range(args.repeats):
        model.zero_grad(set_to_none=True)
        t0, c0 = time.perf_counter(), time.process_time()
        out, state = model(batch)
        loss = model.losses(out, batch, state)[0]["loss"]
        t1 = time.perf_counter()
        loss.backward()
        times.append((t1 - t0, time.perf_counter() - t1, time.process_time() - c0))
    st = Stages()
    with torch.no_grad():
        staged_forward(model, batch, st)
    fwd = min(t[0] for t in times)
    bwd = min(t[1] for t in times)
    return {"config": f"CPU_TINY ({args.cpu_cams} x {CPU_W}x{CPU_H}, 100x100x8)", "stages": st.rows,
            "forward_plus_losses_seconds": fwd, "backward_seconds": bwd, "step_seconds": fwd + bwd,
            "step_cpu_seconds": min(t[2] for t in times),
            "all_steps": times, "peak_rss_mb": rss_mb(),
            "parameters": sum(p.numel() for p in model.parameters())}


class StageClock:
    """Wall time spent inside named callables while installed (a benchmark-only timing wrapper)."""

    def __init__(self):
        self.seconds: dict = {}
        self._undo = []

    def wrap(self, owner, attr: str, name: str):
        fn = getattr(owner, attr)

        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0

        setattr(owner, attr, timed)
        self._undo.append((owner, attr, fn))

    def remove(self):
        for owner, attr, fn in reversed(self._undo):
            setattr(owner, attr, fn)
        self._undo.clear()


def moving_frames(cfg, n_frames: int, cams: int, table, speed_m: float = 2.0) -> list:
    """A sequence of random frames with the ego moving ``speed_m`` forward per frame (first: a scene start)."""
    frames = []
    for i in range(n_frames):
        b = random_batch(cfg, 1, cams, CPU_H, CPU_W, table, seed=i)
        b["is_first"] = torch.tensor([i == 0])
        motion = torch.eye(4, dtype=torch.float64)
        motion[0, 3] = -speed_m if i else 0.0   # the world moves back as the ego drives forward
        b["ego_motion"] = motion[None]
        frames.append(b)
    return frames


def bench_sge(args) -> dict:
    """SGE beside the per-frame model: same CPU config and weights, same frames, in one run.

    Forward (eval, no_grad) over a moving sequence with the state carried; the two models'
    frames alternate so host noise hits both alike. SGE's extra work is split into the
    state step (engine.state fresh / refresh / with_decoded), the feature-aware EMC and,
    in training only, the depth rendering + loss (DS and FoV, forward and backward).
    """
    from engine.state import GaussianState

    k = CPU_TINY["encoder"]["fine"]["num_queries"]
    base = merge(DEFAULTS, copy.deepcopy(CPU_TINY))
    base["splat"]["backend"] = args.backend
    sge_cfg = merge(base, {"encoder": {"type": "streaming", "streaming": {"num_new": k // 4}}})
    torch.manual_seed(0)
    sge = build_model(sge_cfg, OCC3D_NUSCENES).eval()
    per_frame = build_model(base, OCC3D_NUSCENES).eval()
    missing, _ = per_frame.load_state_dict(sge.state_dict(), strict=False)
    assert not missing, missing
    frames = moving_frames(base, max(args.sge_frames + 2, 1 + args.clip_warmup + args.clip_len), args.cpu_cams,
                           OCC3D_NUSCENES)
    clock = StageClock()
    times = {"per_frame": [], "streaming": []}
    states = {"per_frame": None, "streaming": None}
    models = {"per_frame": per_frame, "streaming": sge}
    with torch.no_grad():
        for i, batch in enumerate(frames[:args.sge_frames + 2]):
            if i == 2:  # frames 0-1 warm up (Taichi compiles); time from here, SGE's stages too
                clock.wrap(GaussianState, "fresh", "state step")
                clock.wrap(GaussianState, "refresh", "state step")
                clock.wrap(GaussianState, "with_decoded", "state step")
                clock.wrap(sge.encoder.emc, "forward", "feature-aware EMC")
                clock.seconds.clear()
            for name in (("per_frame", "streaming") if i % 2 else ("streaming", "per_frame")):
                t0 = time.perf_counter()
                _, states[name] = models[name](batch, states[name])
                if i >= 2:
                    times[name].append(time.perf_counter() - t0)
    clock.remove()
    n = len(times["streaming"])
    med = {k: sorted(v)[len(v) // 2] for k, v in times.items()}
    tot = {k: sum(v) for k, v in times.items()}
    # training only: the depth render + loss of the fine Gaussians (DS) and the FoV loss
    sge.train()
    out, st = sge(frames[-1], states["streaming"])
    g = out.encoder_aux.fine
    sge.encoder.losses(out.encoder_aux, frames[-1], {"depth_splat": 1.0, "fov": 1.0})  # compiles the raster
    t0 = time.perf_counter()
    ds = sge.encoder.losses(out.encoder_aux, frames[-1], {"depth_splat": 1.0, "fov": 1.0})
    t1 = time.perf_counter()
    sum(ds.values()).backward(inputs=[g.means, g.opacities] if g.means.requires_grad else None)
    t2 = time.perf_counter()
    stages = {k: v / n for k, v in clock.seconds.items()}
    train = train_steps(models, frames, args)
    return {"config": f"CPU_TINY, K = {k}, M = {k // 4}, {args.cpu_cams} x {CPU_W}x{CPU_H}, eval forward",
            "frames": n, "median_seconds": med, "mean_seconds": {k: v / n for k, v in tot.items()},
            "samples_per_s": {k: n / v for k, v in tot.items()},
            "overhead_pct_mean": 100.0 * (tot["streaming"] - tot["per_frame"]) / tot["per_frame"],
            "overhead_pct_median": 100.0 * (med["streaming"] - med["per_frame"]) / med["per_frame"],
            "sge_stage_seconds_per_frame": stages,
            "sge_stage_pct_of_per_frame_forward": {k: 100.0 * v / med["per_frame"] for k, v in stages.items()},
            "training_depth_render_loss_seconds": {"forward": t1 - t0, "backward": t2 - t1},
            "train_step_seconds": train}


def train_steps(models: dict, frames: list, args) -> dict:
    """Median seconds of one training iteration of each recipe stage, per encoder (alternated).

    single: one frame, forward + losses + backward (SGE: from a fresh state, as in the
    single-frame stage); clip: ``--clip-warmup`` warm-up frames (SGE only: encoder under
    no_grad) then ``--clip-len`` supervised frames with the state carried.
    """
    out = {name: {"single": [], "clip": []} for name in models}
    for m in models.values():
        m.train()
    for rep in range(args.repeats + 1):   # the first round warms up
        for name in (("per_frame", "streaming") if rep % 2 else ("streaming", "per_frame")):
            m = models[name]
            m.zero_grad(set_to_none=True)
            t0 = time.perf_counter()
            o, st = m(frames[0])
            m.losses(o, frames[0], st)[0]["loss"].backward()
            t1 = time.perf_counter()
            st = None
            warm = args.clip_warmup if name == "streaming" else 0
            for f in frames[1:1 + warm]:
                st = m.warmup(f, st)
            for f in frames[1 + warm:1 + warm + args.clip_len]:
                o, st = m(f, st)
                loss, st = m.losses(o, f, st)
                (loss["loss"] / args.clip_len).backward()
                st = st.detach()
            t2 = time.perf_counter()
            if rep:
                out[name]["single"].append(t1 - t0)
                out[name]["clip"].append(t2 - t1)
    med = {n: {k: sorted(v)[len(v) // 2] for k, v in d.items()} for n, d in out.items()}
    for n in med:
        med[n]["recipe_seconds"] = args.single_iters * med[n]["single"] + args.multi_iters * med[n]["clip"]
    med["recipe_ratio"] = med["streaming"]["recipe_seconds"] / med["per_frame"]["recipe_seconds"]
    med["recipe"] = {"single_iters": args.single_iters, "multi_iters": args.multi_iters,
                     "clip_len": args.clip_len, "sge_warmup_frames": args.clip_warmup}
    return med


def sge_table(res: dict) -> str:
    sps, med = res["samples_per_s"], res["median_seconds"]
    lines = [res["config"] + f", {res['frames']} frames",
             f"{'':<28}{'per-frame':>12}{'SGE':>12}",
             f"{'samples/s':<28}{sps['per_frame']:>12.3f}{sps['streaming']:>12.3f}",
             f"{'median s/frame':<28}{med['per_frame']:>12.3f}{med['streaming']:>12.3f}",
             f"overhead: {res['overhead_pct_mean']:+.1f}% (mean), {res['overhead_pct_median']:+.1f}% (median)",
             "SGE's own stages per frame (s, % of the per-frame forward):"]
    for k, v in res["sge_stage_seconds_per_frame"].items():
        lines.append(f"  {k:<26}{v:>10.4f}{res['sge_stage_pct_of_per_frame_forward'][k]:>10.1f}%")
    tr = res["training_depth_render_loss_seconds"]
    lines.append(f"  {'depth render+loss (train)':<26}{tr['forward']:>10.4f} fwd {tr['backward']:.4f} bwd")
    ts = res["train_step_seconds"]
    lines.append(f"{'train step, single (s)':<28}{ts['per_frame']['single']:>12.3f}{ts['streaming']['single']:>12.3f}")
    lines.append(f"{'train step, clip (s)':<28}{ts['per_frame']['clip']:>12.3f}{ts['streaming']['clip']:>12.3f}")
    lines.append(f"{'recipe (s, from the steps)':<28}{ts['per_frame']['recipe_seconds']:>12.0f}"
                 f"{ts['streaming']['recipe_seconds']:>12.0f}   SGE / per-frame {ts['recipe_ratio']:.3f}")
    return "\n".join(lines)


def table(res: dict) -> str:
    lines = [res["config"], f"{'stage':<28}{'wall s':>10}{'CPU s':>10}{'RSS +MB':>10}"]
    for r in res["stages"]:
        lines.append(f"{r['stage']:<28}{r['seconds']:>10.3f}{r['cpu_seconds']:>10.3f}{r['peak_rss_growth_mb']:>10.0f}")
    for k in ("total_seconds", "total_cpu_seconds", "forward_plus_losses_seconds", "backward_seconds", "step_seconds",
              "step_cpu_seconds", "peak_rss_mb"):
        if k in res:
            lines.append(f"{k:<28}{res[k]:>10.3f}")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", default="bench_model.json", help="where to write the results")
    p.add_argument("--backend", default="taichi", choices=["taichi", "torch"], help="splat backend")
    p.add_argument("--skip-paper", action="store_true", help="only the CPU config")
    p.add_argument("--skip-cpu", action="store_true", help="only the paper config")
    p.add_argument("--paper-backbone", default="vovnet99", choices=["vovnet99", "resnet50"])
    p.add_argument("--paper-fine-queries", type=int, default=8192, help="cap the paper run's fine queries")
    p.add_argument("--cpu-cams", type=int, default=6)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--skip-sge", action="store_true", help="skip SGE beside the per-frame model")
    p.add_argument("--sge-frames", type=int, default=20, help="timed frames of the SGE comparison")
    p.add_argument("--single-iters", type=int, default=1100, help="recipe: single-frame iterations (cpu_tiny)")
    p.add_argument("--multi-iters", type=int, default=80, help="recipe: clip iterations (cpu_tiny)")
    p.add_argument("--clip-len", type=int, default=2, help="recipe: supervised frames per clip")
    p.add_argument("--clip-warmup", type=int, default=2, help="recipe: SGE's warm-up frames per clip")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    engine.init("cpu")
    results = {"torch_threads": torch.get_num_threads(), "backend": args.backend,
               "load_average_at_start": os.getloadavg()}
    if not args.skip_cpu:
        results["cpu"] = bench_cpu(args)
        print(table(results["cpu"]), flush=True)
    if not args.skip_sge:
        results["sge_vs_per_frame"] = bench_sge(args)
        print(sge_table(results["sge_vs_per_frame"]), flush=True)
    if not args.skip_paper:
        results["paper"] = bench_paper(args)
        print(table(results["paper"]), flush=True)
    results["provenance"] = provenance.collect(argv=provenance.tool_command(__file__, argv))
    with open(args.json, "w") as f:
        json.dump(results, f, indent=1)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
