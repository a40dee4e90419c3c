"""Where a training iteration's time goes: the trainer's own step, timed part by part.

:func:`profile_steps` runs real iterations of one stage through ``Trainer._step`` (the
same forward, losses, backward, finite checks and optimiser step as a training run)
and splits each iteration's wall time into data loading, the forward of each of the
model's direct sub-modules, the rest of the forward (functions called by the model
itself, e.g. the splat), the losses, the backward pass and the optimiser step plus the
finite checks. An optional ``torch.profiler`` pass lists the operators with the most
self CPU time, forward and backward alike.

The timers read ``time.perf_counter``; on CUDA each one first waits for the device
(``torch.cuda.synchronize``), so that a part is charged its kernels, not their launches.
"""
from __future__ import annotations

import functools
import time
from collections import defaultdict

import torch

from .batch import to_device
from .schedule import build_optimizer, build_scheduler


class PartClock:
    """Wall seconds summed per named part, over the iterations being timed."""

    def __init__(self, cuda: bool = False):
        self.seconds: dict = defaultdict(float)
        self._open: dict = {}
        self._undo: list = []
        self.on = False
        self.cuda = cuda

    def _now(self) -> float:
        if self.cuda:
            torch.cuda.synchronize()
        return time.perf_counter()

    def start(self, name: str) -> None:
        if self.on:
            self._open[name] = self._now()

    def stop(self, name: str) -> None:
        if self.on and name in self._open:
            self.seconds[name] += self._now() - self._open.pop(name)

    def wrap(self, owner, attr: str, name: str) -> None:
        """Time every call of ``owner.attr`` (an instance or class attribute) as ``name``."""
        inner = getattr(owner, attr)

        @functools.wraps(inner)   # keeps what others marked on it (the LR scheduler marks the optimiser's step)
        def timed(*a, **k):
            self.start(name)
            try:
                return inner(*a, **k)
            finally:
                self.stop(name)

        timed.part_clock = name
        had = attr in vars(owner)
        setattr(owner, attr, timed)
        self._undo.append(lambda: setattr(owner, attr, inner) if had else delattr(owner, attr))

    def hook_module(self, module: torch.nn.Module, name: str, within: str | None = None) -> None:
        """Time ``module``'s forward (its __call__, hooks included) as ``name``; with ``within``,
        only the calls made while that part is being timed (a sub-module outside the forward,
        e.g. in SGE's warm-up frames, is not charged to the forward)."""
        def maybe_start(*_):
            if within is None or within in self._open:
                self.start(name)

        pre = module.register_forward_pre_hook(maybe_start)
        post = module.register_forward_hook(lambda *_: self.stop(name))
        self._undo += [pre.remove, post.remove]

    def remove(self) -> None:
        for undo in reversed(self._undo):
            undo()
        self._undo.clear()


def _install(clock: PartClock, trainer) -> None:
    model = trainer.model
    clock.hook_module(model, "forward")
    for name, child in model.named_children():
        clock.hook_module(child, f"forward/{name}", within="forward")
    clock.wrap(model, "losses", "losses")
    if callable(getattr(model, "warmup", None)):
        clock.wrap(model, "warmup", "warm-up frames")
    clock.wrap(torch.Tensor, "backward", "backward")
    clock.wrap(trainer.optimizer, "step", "optimiser step")


def _table(seconds: dict, iters: int, total: float) -> list[dict]:
    """Rows {part, seconds per iteration, % of the iteration}, the forward's rest computed."""
    per = {k: v / iters for k, v in seconds.items()}
    children = sum(v for k, v in per.items() if k.startswith("forward/"))
    if "forward" in per:
        per["forward/(model's own code)"] = per["forward"] - children
    order = (["data"] + sorted(k for k in per if k.startswith("forward/")) +
             ["forward", "warm-up frames", "losses", "backward", "optimiser step", "rest of the step"])
    per["rest of the step"] = per.pop("step") - sum(per.get(k, 0.0) for k in
                                                    ("forward", "warm-up frames", "losses", "backward",
                                                     "optimiser step"))
    it = total / iters
    return [{"part": k, "seconds": per[k], "pct": 100.0 * per[k] / it} for k in order if k in per]


def profile_steps(trainer, stage: str = "single", iters: int = 10, warmup: int = 3,
                  top_ops: int = 0, op_iters: int = 2) -> dict:
    """Time ``iters`` training iterations of ``stage`` after ``warmup`` untimed ones.

    Args:
        trainer: a :class:`~.trainer.Trainer` (its model, data and step are used; its
            work dir is not written).
        stage: ``"single"`` or ``"multi"``.
        iters, warmup: timed and untimed iterations (the first ones compile Taichi kernels).
        top_ops: > 0 adds a ``torch.profiler`` pass of ``op_iters`` more iterations and
            returns that many operators by self CPU time.

    Returns:
        {"stage", "iterations", "seconds_per_iteration", "cpu_seconds_per_iteration" (the
        process's CPU time, all its threads: on a shared host it moves less than the wall
        clock), "parts": [{part, seconds, pct}], "top_ops": [{name, self_cpu_s, pct, calls}]
        (per iteration)}.
    """
    if stage not in trainer.stages:
        raise ValueError(f"stage {stage!r} is not enabled in this config (enabled: {trainer.stages})")
    if iters < 1 or warmup < 0:
        raise ValueError(f"iters must be >= 1 and warmup >= 0, got {iters} and {warmup}")
    _, sampler, loader, _, total = trainer._stage_data(stage)
    lr_scale = float(trainer.tcfg["multi"]["lr_scale"]) if stage == "multi" else 1.0
    trainer.optimizer = build_optimizer(trainer.model, trainer.tcfg["optimizer"], lr_scale)
    trainer.scheduler = build_scheduler(trainer.optimizer, max(total, warmup + iters + op_iters),
                                        trainer.tcfg["schedule"])
    trainer.model.train()
    clock = PartClock(cuda=trainer.device.type == "cuda")
    _install(clock, trainer)   # after the scheduler, whose own wrapper of the optimiser's step stays inside

    def batches():
        epoch = 0
        while True:
            sampler.set_epoch(epoch)
            yield from loader
            epoch += 1

    source = batches()

    def one(where: str) -> None:
        clock.start("data")
        batch = to_device(next(source), trainer.device)
        clock.stop("data")
        clock.start("step")
        trainer._step(batch, stage, where)
        clock.stop("step")

    try:
        for i in range(warmup):
            one(f"profile warm-up {i}")
        clock.on = True
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(iters):
            one(f"profile iteration {i}")
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        clock.on = False
        ops = []
        if top_ops > 0:
            from torch.profiler import ProfilerActivity, profile

            with profile(activities=[ProfilerActivity.CPU]) as prof:
                for i in range(op_iters):
                    one(f"profiler iteration {i}")
            events = [e for e in prof.key_averages() if e.self_cpu_time_total > 0]
            events.sort(key=lambda e: e.self_cpu_time_total, reverse=True)
            all_self = sum(e.self_cpu_time_total for e in events) or 1.0
            ops = [{"name": e.key, "self_cpu_s": e.self_cpu_time_total / 1e6 / op_iters,
                    "pct": 100.0 * e.self_cpu_time_total / all_self, "calls": e.count // op_iters}
                   for e in events[:top_ops]]
    finally:
        clock.remove()
    return {"stage": stage, "iterations": iters, "seconds_per_iteration": wall / iters,
            "cpu_seconds_per_iteration": cpu / iters,
            "parts": _table(dict(clock.seconds), iters, wall), "top_ops": ops,
            "threads": torch.get_num_threads()}


def format_profile(res: dict) -> str:
    """The profile as a text table."""
    cpu = f" ({res['cpu_seconds_per_iteration']:.3f} s CPU)" if "cpu_seconds_per_iteration" in res else ""
    lines = [f"stage {res['stage']}: {res['seconds_per_iteration']:.3f} s per iteration over "
             f"{res['iterations']} iterations{cpu}, {res['threads']} torch thread(s)",
             f"{'part':<40}{'s / iter':>10}{'%':>8}"]
    lines += [f"{r['part']:<40}{r['seconds']:>10.4f}{r['pct']:>8.1f}" for r in res["parts"]]
    if res["top_ops"]:
        lines += ["", f"{'operator (self CPU, profiler on)':<56}{'s / iter':>10}{'%':>8}{'calls':>8}"]
        lines += [f"{r['name'][:55]:<56}{r['self_cpu_s']:>10.4f}{r['pct']:>8.1f}{r['calls']:>8}"
                  for r in res["top_ops"]]
    return "\n".join(lines)


__all__ = ["PartClock", "format_profile", "profile_steps"]
