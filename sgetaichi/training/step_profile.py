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
import math
import time
from collections import defaultdict

import torch

from .batch import to_device
from .schedule import build_optimizer, build_scheduler


class PartClock:
    """Seconds summed per named part, over the iterations being timed: wall time, or the
    process's CPU time with ``cpu`` (all its threads, Taichi's included)."""

    def __init__(self, cuda: bool = False, cpu: bool = False):
        self.seconds: dict = defaultdict(float)
        self._open: dict = {}
        self._undo: list = []
        self.on = False
        self.cuda = cuda
        self.cpu = cpu

    def _now(self) -> float:
        if self.cuda:
            torch.cuda.synchronize()
        return time.process_time() if self.cpu else time.perf_counter()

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
             ["forward", "warm-up frames", "predict", "losses", "backward", "optimiser step", "rest of the step"])
    per["rest of the step"] = per.pop("step") - sum(per.get(k, 0.0) for k in
                                                    ("forward", "warm-up frames", "predict", "losses", "backward",
                                                     "optimiser step"))
    it = total / iters
    return [{"part": k, "seconds": per[k], "pct": 100.0 * per[k] / it} for k in order if k in per]


class _StepRunner:
    """One trainer's real training iterations of one stage, each timed in wall and CPU seconds.

    The part clock is installed around each iteration and removed after it, so several
    runners (several configs) can take turns in one process without timing each other.
    """

    def __init__(self, trainer, stage: str, cpu_clock: bool = False):
        if stage not in trainer.stages:
            raise ValueError(f"stage {stage!r} is not enabled in this config (enabled: {trainer.stages})")
        self.trainer, self.stage = trainer, stage
        _, self.sampler, self.loader, _, self.total = trainer._stage_data(stage)
        self.clock = PartClock(cuda=trainer.device.type == "cuda", cpu=cpu_clock)
        self.source = self._batches()
        self.wall: list[float] = []
        self.cpu: list[float] = []

    def prepare(self, steps: int) -> None:
        t = self.trainer
        lr_scale = float(t.tcfg["multi"]["lr_scale"]) if self.stage == "multi" else 1.0
        t.optimizer = build_optimizer(t.model, t.tcfg["optimizer"], lr_scale)
        t.scheduler = build_scheduler(t.optimizer, max(self.total, steps), t.tcfg["schedule"])
        t.model.train()

    def _batches(self):
        epoch = 0
        while True:
            self.sampler.set_epoch(epoch)
            yield from self.loader
            epoch += 1

    def one(self, where: str, timed: bool) -> None:
        """One iteration; with ``timed`` its parts and its wall / CPU seconds are recorded."""
        clock = self.clock
        torch.set_num_threads(self.threads)
        self._install()
        try:
            clock.on = timed
            fetched = self._fetch()
            w0, c0 = time.perf_counter(), time.process_time()
            clock.start("data")
            batch = self._batch(fetched)
            clock.stop("data")
            clock.start("step")
            self._run(batch, where)
            clock.stop("step")
            if timed:
                self.wall.append(time.perf_counter() - w0)
                self.cpu.append(time.process_time() - c0)
        finally:
            clock.on = False
            self._uninstall()

    # the pieces :meth:`one` is made of; :class:`_EvalRunner` replaces them
    def _install(self) -> None:
        _install(self.clock, self.trainer)   # after the scheduler, whose own wrapper of the optimiser's step stays inside

    def _uninstall(self) -> None:
        self.clock.remove()

    def _fetch(self):
        """Untimed work before the iteration's clock starts (nothing for a training step)."""
        return None

    def _batch(self, fetched):
        return to_device(next(self.source), self.trainer.device)

    def _run(self, batch, where: str) -> None:
        self.trainer._step(batch, self.stage, where)

    @property
    def threads(self) -> int:
        n = self.trainer.tcfg.get("num_threads")
        return int(n) if n else torch.get_num_threads()

    def result(self) -> dict:
        iters = len(self.wall)
        total = sum(self.cpu) if self.clock.cpu else sum(self.wall)
        return {"stage": self.stage, "iterations": iters, "seconds_per_iteration": sum(self.wall) / iters,
                "cpu_seconds_per_iteration": sum(self.cpu) / iters,
                "median_seconds": _median(self.wall), "median_cpu_seconds": _median(self.cpu),
                "clock": "cpu" if self.clock.cpu else "wall",
                "parts": _table(dict(self.clock.seconds), iters, total), "threads": self.threads}


class _EvalRunner(_StepRunner):
    """The evaluation forward of one trainer's model: ``model(batch, state)`` then ``model.predict``,
    under ``torch.no_grad`` in eval mode, over the val split's frames in scene order with the state
    carried as :func:`~.evaluate.evaluate` carries it (fresh at each scene's first frame).

    The same interface as :class:`_StepRunner`, so :func:`profile_steps` and :func:`compare_steps`
    time the test-time forward with ``stage="eval"``; the parts are each sub-module's forward and
    ``predict`` (the panoptic read-out and the tracker). Metrics are not computed.
    """

    def __init__(self, trainer, cpu_clock: bool = False):
        from .eval_data import build_eval_dataset

        self.trainer, self.stage = trainer, "eval"
        self.dataset = build_eval_dataset(trainer.cfg, trainer.comp)
        self.clock = PartClock(cuda=trainer.device.type == "cuda", cpu=cpu_clock)
        self.source = self._frames()
        self.state = None
        self.wall, self.cpu = [], []

    def _frames(self):
        from .evaluate import scene_sequences

        seqs = scene_sequences(self.dataset)
        while True:
            for _, indices in seqs:
                for j, i in enumerate(indices):
                    yield j == 0, self.dataset[i]

    def prepare(self, steps: int) -> None:
        pass

    def _install(self) -> None:
        model = self.trainer.model
        self._was_training = model.training
        model.eval()
        self.clock.hook_module(model, "forward")
        for name, child in model.named_children():
            self.clock.hook_module(child, f"forward/{name}", within="forward")
        self.clock.wrap(model, "predict", "predict")

    def _uninstall(self) -> None:
        self.clock.remove()
        self.trainer.model.train(self._was_training)

    def _fetch(self):
        first, item = next(self.source)
        if first:
            self.state = None
        return item

    def _batch(self, item):
        return to_device(self.trainer.comp.collate([item]), self.trainer.device)

    def _run(self, batch, where: str) -> None:
        model = self.trainer.model
        with torch.no_grad():
            out, self.state = model(batch, self.state)
            _, self.state = model.predict(out, self.state)


def _runner(trainer, stage: str, cpu_clock: bool):
    return _EvalRunner(trainer, cpu_clock) if stage == "eval" else _StepRunner(trainer, stage, cpu_clock)


def _median(xs: list[float]) -> float:
    s = sorted(xs)
    n = len(s)
    return 0.5 * (s[(n - 1) // 2] + s[n // 2])


def profile_steps(trainer, stage: str = "single", iters: int = 10, warmup: int = 3,
                  top_ops: int = 0, op_iters: int = 2, cpu_clock: bool = False, by_shape: bool = False,
                  by_kind: bool = False) -> dict:
    """Time ``iters`` training iterations of ``stage`` after ``warmup`` untimed ones.

    Args:
        trainer: a :class:`~.trainer.Trainer` (its model, data and step are used; its
            work dir is not written).
        stage: ``"single"`` or ``"multi"`` (a training step), or ``"eval"`` (the test-time
            forward and read-out, :class:`_EvalRunner`).
        iters, warmup: timed and untimed iterations (the first ones compile Taichi kernels).
        top_ops: > 0 adds a ``torch.profiler`` pass of ``op_iters`` more iterations and
            returns that many operators by self CPU time.
        cpu_clock: split the parts by process CPU time instead of wall time (steadier on a
            shared host; with one thread the two agree on an idle one).
        by_shape: the operator rows split by input shapes (one row per layer size).
        by_kind: also every operator of the profiler pass summed by :func:`op_kind`, as
            ``op_kinds`` (a profiler pass runs when ``top_ops`` or ``by_kind`` asks for one).

    Returns:
        {"stage", "iterations", "seconds_per_iteration", "cpu_seconds_per_iteration",
        "median_seconds", "median_cpu_seconds", "parts": [{part, seconds, pct}],
        "top_ops": [{name, self_cpu_s, pct, calls, gflop (profiler's estimate, 0 where it has
        none), shapes (with by_shape)}] (per iteration), "threads"}.
    """
    if iters < 1 or warmup < 0:
        raise ValueError(f"iters must be >= 1 and warmup >= 0, got {iters} and {warmup}")
    run = _runner(trainer, stage, cpu_clock)
    run.prepare(warmup + iters + op_iters)
    for i in range(warmup):
        run.one(f"profile warm-up {i}", timed=False)
    for i in range(iters):
        run.one(f"profile iteration {i}", timed=True)
    res = run.result()
    res["top_ops"], res["op_kinds"] = (_top_ops(run, top_ops, op_iters, by_shape, by_kind)
                                       if top_ops > 0 or by_kind else ([], []))
    return res


def compare_steps(trainers: dict, stage: str = "single", iters: int = 10, warmup: int = 3,
                  cpu_clock: bool = False) -> dict:
    """Time several trainers' iterations alternately (A, B, A, B, ...) in one process.

    Each variant runs its own real steps on its own data; taking turns puts every
    variant under the same host load, so their ratio holds on a busy machine where
    two separate runs would not compare. The first name is the reference.

    Returns ``{"variants": {name: profile_steps-like result}, "reference": first name,
    "ratios": {name: {"wall": median wall / reference's, "cpu": median CPU / reference's}}}``.
    """
    if iters < 1 or warmup < 0:
        raise ValueError(f"iters must be >= 1 and warmup >= 0, got {iters} and {warmup}")
    if len(trainers) < 2:
        raise ValueError(f"compare_steps needs at least two trainers, got {len(trainers)}")
    runs = {name: _runner(t, stage, cpu_clock) for name, t in trainers.items()}
    for r in runs.values():
        r.prepare(warmup + iters)
    for i in range(warmup):
        for r in runs.values():
            r.one(f"profile warm-up {i}", timed=False)
    for i in range(iters):
        for r in runs.values():
            r.one(f"profile iteration {i}", timed=True)
    res = {name: r.result() for name, r in runs.items()}
    ref = next(iter(res))
    ratios = {name: {"wall": v["median_seconds"] / res[ref]["median_seconds"],
                     "cpu": v["median_cpu_seconds"] / res[ref]["median_cpu_seconds"]} for name, v in res.items()}
    return {"variants": res, "reference": ref, "ratios": ratios}


OP_KINDS = ("3D convolutions 3x3x3", "3D convolutions 1x1x1", "2D convolutions", "matrix products and attention",
            "Taichi kernels", "passes over large tensors", "small operators")
LARGE = 1_000_000   # elements: a (16, 100, 100, 8) volume is 1.28 M; image features of 6 cameras are below


def op_kind(name: str, shapes) -> str:
    """Which of :data:`OP_KINDS` one profiled operator is, from its name and input shapes.

    Convolutions (forward or backward) by their weight's rank and kernel, matrix products and
    attention by name, Taichi kernels by their autograd function's name; any other operator is a
    pass over a large tensor when one of its inputs holds at least :data:`LARGE` elements (the
    memory-bound work on the voxel volumes), else a small operator (dispatch-bound).
    """
    shapes = [list(x) for x in (shapes or []) if isinstance(x, (list, tuple))]
    if "conv" in name and "transpose" not in name:
        # a conv3d call's inputs are (input, weight, ...), its backward's (grad, input, weight, ...):
        # a 5D weight's trailing dims are the kernel (the 5D volumes are never a 3x3x3 cube)
        if any(len(x) == 5 for x in shapes):
            cube3 = any(x[2:] == [3, 3, 3] for x in shapes if len(x) == 5)
            return "3D convolutions 3x3x3" if cube3 else "3D convolutions 1x1x1"
        if any(len(x) == 4 for x in shapes):
            return "2D convolutions"
    if any(t in name for t in ("mm", "linear", "matmul", "scaled_dot_product", "einsum", "baddbmm")):
        return "matrix products and attention"
    if not name.startswith("aten::") and ("Function" in name or "taichi" in name.lower()):
        return "Taichi kernels"
    if any(math.prod(x) >= LARGE for x in shapes):
        return "passes over large tensors"
    return "small operators"


def _op_kinds(events, op_iters: int) -> list[dict]:
    """Every profiled operator's self CPU time summed by :func:`op_kind` (per iteration)."""
    total = sum(e.self_cpu_time_total for e in events) or 1.0
    acc = {k: [0.0, 0] for k in OP_KINDS}
    for e in events:
        kind = op_kind(e.key, getattr(e, "input_shapes", None))
        acc[kind][0] += e.self_cpu_time_total
        acc[kind][1] += e.count
    return [{"kind": k, "self_cpu_s": v[0] / 1e6 / op_iters, "pct": 100.0 * v[0] / total,
             "calls": v[1] // op_iters, "us_per_call": v[0] / max(v[1], 1)} for k, v in acc.items()]


def _top_ops(run: _StepRunner, top_ops: int, op_iters: int, by_shape: bool = False,
             by_kind: bool = False) -> tuple[list[dict], list[dict]]:
    """The ``top_ops`` operators with the most self CPU time over ``op_iters`` more iterations,
    and with ``by_kind`` every operator's time summed by :func:`op_kind` (else an empty list).

    Each row gives the profiler's FLOP estimate where it has one (convolutions and matrix
    products), so a row's achieved GFLOP/s says how close the operator runs to the core's
    peak; with ``by_shape`` rows are split by input shapes (one row per layer size).
    """
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], record_shapes=by_shape or by_kind, with_flops=True) as prof:
        for i in range(op_iters):
            run.one(f"profiler iteration {i}", timed=False)
    kinds = []
    if by_kind:
        shaped = [e for e in prof.key_averages(group_by_input_shape=True) if e.self_cpu_time_total > 0]
        kinds = _op_kinds(shaped, op_iters)
    events = [e for e in prof.key_averages(group_by_input_shape=by_shape) if e.self_cpu_time_total > 0]
    events.sort(key=lambda e: e.self_cpu_time_total, reverse=True)
    all_self = sum(e.self_cpu_time_total for e in events) or 1.0
    rows = []
    for e in events[:top_ops]:
        flops = float(getattr(e, "flops", 0) or 0) / op_iters
        row = {"name": e.key, "self_cpu_s": e.self_cpu_time_total / 1e6 / op_iters,
               "pct": 100.0 * e.self_cpu_time_total / all_self, "calls": e.count // op_iters,
               "gflop": flops / 1e9}
        if by_shape:
            row["shapes"] = str(e.input_shapes)
        rows.append(row)
    return rows, kinds


def format_profile(res: dict) -> str:
    """The profile as a text table."""
    lines = [f"stage {res['stage']}: {res['seconds_per_iteration']:.3f} s per iteration over "
             f"{res['iterations']} iterations, {res['threads']} torch thread(s) "
             f"(median {res['median_seconds']:.3f} s wall, {res['median_cpu_seconds']:.3f} s CPU)",
             f"{'part (' + res['clock'] + ' clock)':<40}{'s / iter':>10}{'%':>8}"]
    lines += [f"{r['part']:<40}{r['seconds']:>10.4f}{r['pct']:>8.1f}" for r in res["parts"]]
    if res["top_ops"]:
        lines += ["", f"{'operator (self CPU, profiler on)':<56}{'s / iter':>10}{'%':>8}{'calls':>8}"
                      f"{'GFLOP':>8}{'GFLOP/s':>9}"]
        for r in res["top_ops"]:
            rate = f"{r['gflop'] / r['self_cpu_s']:>9.1f}" if r.get("gflop") else f"{'':>9}"
            lines.append(f"{r['name'][:55]:<56}{r['self_cpu_s']:>10.4f}{r['pct']:>8.1f}{r['calls']:>8}"
                         f"{r.get('gflop', 0):>8.2f}{rate}")
            if "shapes" in r:
                lines.append(f"    {r['shapes'][:150]}")
    if res.get("op_kinds"):
        lines += ["", f"{'every operator by kind (self CPU, profiler on)':<48}{'s / iter':>10}{'%':>8}{'calls':>8}"
                      f"{'us / call':>11}"]
        lines += [f"{r['kind']:<48}{r['self_cpu_s']:>10.4f}{r['pct']:>8.1f}{r['calls']:>8}{r['us_per_call']:>11.1f}"
                  for r in res["op_kinds"]]
    return "\n".join(lines)


def format_comparison(res: dict) -> str:
    """A comparison as one line per variant (medians and ratios to the reference), then each split."""
    ref = res["reference"]
    lines = [f"{'variant':<28}{'wall s':>9}{'CPU s':>9}{'wall x':>9}{'CPU x':>9}   (medians over "
             f"{res['variants'][ref]['iterations']} alternated iterations; x = / {ref})"]
    for name, v in res["variants"].items():
        r = res["ratios"][name]
        lines.append(f"{name[:27]:<28}{v['median_seconds']:>9.3f}{v['median_cpu_seconds']:>9.3f}"
                     f"{r['wall']:>9.3f}{r['cpu']:>9.3f}")
    for name, v in res["variants"].items():
        lines += ["", f"== {name}", format_profile(dict(v, top_ops=[]))]
    return "\n".join(lines)


__all__ = ["PartClock", "compare_steps", "format_comparison", "format_profile", "profile_steps"]
