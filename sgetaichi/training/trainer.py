"""The two-stage trainer of the LaGS recipe, with the warm-up clips of SGE.

Stage ``"single"``: per-frame pre-training; each sample is one frame, the model
starts from an empty state, and the scene is flipped / rotated in 3D
(:mod:`.augment`). Stage ``"multi"``: each sample is a clip of ``clip_len``
consecutive frames; the state runs through the clip, gradients are cut between
frames (``model.detach_state``), each frame's loss is back-propagated at once
(memory of one frame) and the clip makes one optimiser step.

Warm-up (``train.<stage>.warmup_frames: W``, default 0): a sample becomes a clip
of W + S consecutive frames (S = 1 supervised frame in stage single,
``clip_len`` in stage multi; so f1p7 is W=7 + S=1 and f3p5 is W=5 + S=3). The W
warm-up frames only build the state, ``state = model.warmup(frame, state)``
under ``torch.no_grad()`` (encoder only: no decoder, no loss, no gradient), then
the S supervised frames run as above. The per-frame model's ``warmup`` returns at
once (its encoder carries nothing), so both encoders train on the same clips. Each
supervised frame carries the clip's camera masks, ego poses and scene starts up to
it, warm-up frames included (``clip_history``, read by ``model.loss.region:
observed``). A clip's augmentation is one draw for all its frames
(``train.<stage>.augment``; off in stage multi by default), and so is the
train-time image rescale (``augment.image_rescale``, :mod:`.image_rescale`).

Each stage has its own AdamW and one-cycle cosine schedule (warm-up then decay
to ``min_lr_ratio``), like LaGS' separate pre-training and tracking runs. The
model keeps its weights from one stage to the next.

Finite values: after the backward pass of a step every gradient is checked, and
after the optimiser step every parameter. A non-finite loss or gradient either
stops the run with an error naming the step and the first bad parameter
(``train.nonfinite.action: stop``, the default: a diverging run should be seen,
not papered over) or skips the step (``skip``: no optimiser or EMA update, the
schedule moves on; more than ``max_consecutive_skips`` in a row stop the run). A
non-finite parameter after the step always stops (it cannot be undone), and no
checkpoint holding a non-finite tensor is ever written (:mod:`.checkpoint`).

Exact resume: a checkpoint holds the model, EMA, optimiser, scheduler, every
rank's RNG states and the data position (stage, iteration, epoch, the epoch's
sample order). Sample order and augmentation draws are functions of (seed,
epoch, index) and the DataLoader has its own generator, so nothing else feeds
on the global RNG streams between checkpoints except the model itself.
"""
from __future__ import annotations

import contextlib
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from sgetaichi import config as config_mod
from . import checkpoint as ckpt_mod
from . import distributed as dist_mod
from .augment import SceneAugment
from .batch import batch_size, clip_length, frame_of, to_device
from .components import Components, class_table_for
from .ema import ModelEMA
from .evaluate import evaluate_config
from .image_rescale import ImageRescale
from .launch import autocast_context, configure_allocator, seed_everything, set_threads
from .logging import TrainLogger
from .sampler import ResumableSampler
from .schedule import build_optimizer, build_scheduler

STAGES = ("single", "multi")
#: what a supervised frame of a clip sees of the clip so far (batch["clip_history"])
HISTORY_KEYS = ("mask_camera", "ego_to_global", "is_first")


def grid_geometry(dataset) -> tuple[tuple[float, float, float], float]:
    """(origin (3,) metres, voxel size metres) of the dataset's voxel grid.

    Looks for ``grid`` (a VoxelGrid, or a dict with "range" and "voxel_size") or
    ``grid_range`` + ``voxel_size`` on the dataset and on what it wraps (``reader``,
    ``frames``, ``dataset``).
    """
    todo, seen = [dataset], set()
    while todo:
        obj = todo.pop(0)
        if obj is None or id(obj) in seen:
            continue
        seen.add(id(obj))
        grid = getattr(obj, "grid", None)
        if grid is not None and hasattr(grid, "origin"):
            return tuple(grid.origin), float(grid.voxel_size)
        if isinstance(grid, dict) and "range" in grid:
            return tuple(grid["range"][:3]), float(grid["voxel_size"])
        rng, vs = getattr(obj, "grid_range", None), getattr(obj, "voxel_size", None)
        if rng is not None and vs is not None:
            return tuple(rng[:3]), float(vs)
        todo += [getattr(obj, k, None) for k in ("reader", "frames", "dataset") if not isinstance(
            getattr(obj, k, None), (list, tuple))]
    raise ValueError(f"{type(dataset).__name__} exposes no voxel grid (grid / grid_range + voxel_size); "
                     "the 3D augmentation needs it")


def run_warmup(model, frames: list, autocast=contextlib.nullcontext, state=None):
    """The state after ``model.warmup(frame, state)`` over ``frames`` (W frame batches), detached.

    Runs under ``torch.no_grad()``: warm-up frames leave no gradient on any
    parameter and no graph in the state. With no frames the state is returned as given.
    """
    if not frames:
        return state
    with torch.no_grad():
        for frame in frames:
            with autocast():
                state = model.warmup(frame, state)
    return model.detach_state(state)


class Trainer:
    """Builds everything from a validated config and runs both stages.

    Args:
        cfg: a config from :func:`sgetaichi.config.load_config`.
        work_dir: checkpoints, logs and the resolved config go here.
        components: model / dataset / collate builders (default: the real packages).
        ctx: the distributed context (default: single process on CPU).
        resume: True to continue from the latest checkpoint in ``work_dir``, or a path.
    """

    def __init__(self, cfg: dict, work_dir, components: Components | None = None,
                 ctx: dist_mod.DistContext | None = None, resume=False):
        self.cfg = cfg
        self.tcfg = cfg["train"]
        # What results.json records of the run (sgetaichi.provenance); run_training fills in the
        # config path and overrides, a trainer built in code records the command alone.
        self.provenance: dict | None = None
        self.work_dir = Path(work_dir)
        self.comp = components or Components.default()
        self.ctx = ctx or dist_mod.DistContext()
        self.device = self.ctx.device
        self.seed = int(self.tcfg["seed"])
        set_threads(self.tcfg["num_threads"])
        configure_allocator(self.tcfg["allocator"])
        self.stages = [s for s in STAGES if self.tcfg[s]["enabled"]]
        if not self.stages:
            raise ValueError("train.single.enabled and train.multi.enabled are both false: nothing to train")

        ckpt = None
        self.resume_notes: list[str] = []
        self.resumed_from = None
        if resume:
            if self.ctx.is_main:
                self.resume_notes += [f"removed {p.name}, the temporary file of an interrupted write"
                                      for p in ckpt_mod.remove_stale_temp_files(self.work_dir)]
            if resume is True:
                path, ckpt, notes = ckpt_mod.find_resumable(self.work_dir)
                self.resume_notes += notes
            else:
                path = Path(resume)
                if path.is_dir():
                    raise ckpt_mod.CheckpointError(
                        f"--resume {path} is a directory: give a checkpoint file, or --resume alone for the "
                        "latest intact checkpoint of the work dir")
                ckpt = ckpt_mod.load_checkpoint(path)
            if "position" not in ckpt or "optimizer" not in ckpt:
                raise ckpt_mod.CheckpointError(
                    f"checkpoint {path} holds weights only (no training position / optimizer): it cannot be "
                    "resumed; resume from a checkpoints/iter_*.pth file")
            self.resumed_from = path
            if self.ctx.is_main:
                for note in self.resume_notes:
                    print(f"[sgetaichi] resume: {note}")
            if ckpt.get("config") not in (None, cfg) and self.ctx.is_main:
                print(f"[sgetaichi] warning: the config differs from the one saved in {path}; using the new one")
        self._ckpt = ckpt

        # Same initial weights on every rank (DDP also broadcasts rank 0's).
        seed_everything(self.seed)
        first_set = self._build_dataset(self.stages[0])
        self.class_table = class_table_for(first_set, cfg["data"])
        self._first_set = (self.stages[0], first_set)
        self.model = self.comp.build_model(cfg["model"], self.class_table).to(self.device)
        for stage in self.stages:
            if self.warmup_frames(stage) and not callable(getattr(self.model, "warmup", None)):
                raise ValueError(f"train.{stage}.warmup_frames={self.warmup_frames(stage)} needs a model with a "
                                 f"warmup(frame, state) method; {type(self.model).__name__} has none")
        ecfg = self.tcfg["ema"]
        self.ema = (ModelEMA(self.model, ecfg["decay"], ecfg["warmup"], ecfg["start_iter"])
                    if ecfg["enabled"] else None)
        self.ddp = dist_mod.wrap_ddp(self.model, self.ctx, self.tcfg["find_unused_parameters"])

        self.position = {"stage_index": 0, "iteration": 0, "global_step": 0, "done": False}
        if ckpt is not None:
            ckpt_mod.check_encoder_type(ckpt, cfg["model"], self.resumed_from)
            try:
                self.model.load_state_dict(ckpt["model"])
                if self.ema is not None and ckpt.get("ema") is not None:
                    self.ema.load_state_dict(ckpt["ema"])
            except RuntimeError as e:
                raise ckpt_mod.CheckpointError(
                    f"checkpoint {self.resumed_from} does not fit the model of this config: {e}") from None
            self.position = dict(ckpt["position"])
            states = ckpt["rng"]
            ckpt_mod.set_rng_state(states[self.ctx.rank % len(states)], self.model)
        else:
            seed_everything(self.seed + 1000 * self.ctx.rank)
        self.logger = None
        self.optimizer = None
        self.scheduler = None
        self._param_names = {id(p): n for n, p in self.model.named_parameters()}
        self._consecutive_skips = 0

    @property
    def complete(self) -> bool:
        """True when every stage has been trained (a resumed finished run has nothing left to do)."""
        return bool(self.position.get("done"))

    # ------------------------------------------------------------- building
    def warmup_frames(self, stage: str) -> int:
        """W: the warm-up frames before each sample's supervised frames (0: none)."""
        return int(self.tcfg[stage]["warmup_frames"])

    def supervised_frames(self, stage: str) -> int:
        """S: the frames of a sample that get a loss (1 in stage single, clip_len in stage multi)."""
        return int(self.tcfg["multi"]["clip_len"]) if stage == "multi" else 1

    def clip_frames(self, stage: str) -> int | None:
        """W + S frames per sample, or None for the single frames of stage single without warm-up."""
        W = self.warmup_frames(stage)
        return W + self.supervised_frames(stage) if stage == "multi" or W else None

    def _clip_keys(self, stage: str) -> str:
        W, S = self.warmup_frames(stage), self.supervised_frames(stage)
        s_key = "train.multi.clip_len" if stage == "multi" else "the 1 supervised frame of stage single"
        return f"train.{stage}.warmup_frames ({W}) + {s_key} ({S}) = {W + S}"

    def _build_dataset(self, stage: str):
        kwargs = config_mod.data_kwargs(self.cfg, "train")
        clip = self.clip_frames(stage)
        if "clip_len" in config_mod.data_schema(self.comp.build_dataset):
            kwargs["clip_len"] = clip
        elif self.warmup_frames(stage):
            raise ValueError(f"stage {stage}: {self._clip_keys(stage)} frames per clip, but the dataset builder "
                             "takes no clip_len")
        try:
            ds = self.comp.build_dataset(**kwargs)
        except ValueError as e:   # e.g. "no scene has N frames" (DatasetError is a ValueError)
            if clip is None:
                raise
            raise type(e)(f"{e} (stage {stage} asks for clips of {self._clip_keys(stage)} frames)") from None
        if clip is not None and len(ds) == 0:
            raise ValueError(f"stage {stage}: no scene holds a clip of {self._clip_keys(stage)} frames")
        have = getattr(ds, "clip_len", None)
        if clip is not None and have is not None and int(have) != clip:
            raise ValueError(f"stage {stage}: the dataset's clips have {have} frames; {self._clip_keys(stage)} "
                             "are needed")
        return ds

    def _stage_data(self, stage: str):
        if self._first_set is not None and self._first_set[0] == stage:
            ds = self._first_set[1]
            self._first_set = None
        else:
            ds = self._build_dataset(stage)
        aug = self.tcfg[stage]["augment"]
        if aug["image_rescale"] is not None:   # under the 3D augmentation: it reloads the images
            ds = ImageRescale(ds, *aug["image_rescale"], seed=self.seed, key=f"train.{stage}.augment.image_rescale")
        if aug["flip_prob"] > 0 or aug["max_rotation_deg"] > 0:
            origin, vs = grid_geometry(ds)
            ds = SceneAugment(ds, aug["flip_prob"], aug["max_rotation_deg"], origin, vs,
                              self.class_table.free_class, seed=self.seed)
        sampler = ResumableSampler(len(ds), self.seed, self.ctx.rank, self.ctx.world_size)
        bs = int(self.tcfg["batch_size"])
        per_epoch = len(sampler.shard()) // bs
        if per_epoch == 0:
            raise ValueError(f"stage {stage}: {len(ds)} samples over {self.ctx.world_size} ranks "
                             f"make no full batch of {bs}")
        loader = DataLoader(ds, batch_size=bs, sampler=sampler, collate_fn=self.comp.collate,
                            num_workers=int(self.tcfg["num_workers"]), drop_last=True,
                            generator=torch.Generator().manual_seed(self.seed),
                            pin_memory=self.device.type == "cuda")
        scfg = self.tcfg[stage]
        total = int(scfg["max_iters"]) if scfg["max_iters"] else int(scfg["epochs"]) * per_epoch
        return ds, sampler, loader, per_epoch, total

    def stage_lengths(self) -> dict:
        """Iterations of each enabled stage (builds the datasets)."""
        return {s: self._stage_data(s)[4] for s in self.stages}

    # ------------------------------------------------------------ checkpoint
    def _save(self, stage: str, it: int, epoch: int, order, global_step: int, done: bool) -> None:
        """Checkpoint after ``it`` iterations of ``stage``; ``order`` is the running epoch's sample order."""
        rng = dist_mod.all_gather_objects(ckpt_mod.rng_state(self.model), self.ctx)
        if self.ctx.is_main:
            position = {"stage": stage, "stage_index": self.stages.index(stage), "iteration": it,
                        "epoch": epoch, "sampler_order": list(order) if order is not None else None, "global_step": global_step,
                        "done": done}
            state = {"format": ckpt_mod.FORMAT, "version": ckpt_mod.VERSION,
                     "model": self.model.state_dict(),
                     "ema": self.ema.state_dict() if self.ema is not None else None,
                     "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                     "rng": rng, "position": position, "config": self.cfg}
            ckpt_mod.save_checkpoint(state, ckpt_mod.checkpoint_dir(self.work_dir) / ckpt_mod.checkpoint_name(global_step))
            ckpt_mod.prune_checkpoints(self.work_dir, int(self.tcfg["keep_checkpoints"]))
        dist_mod.barrier(self.ctx)

    def save_final(self) -> Path | None:
        """Weights-only checkpoint ``work_dir/model_final.pth`` (model, EMA, config): small, shippable."""
        if not self.ctx.is_main:
            return None
        state = {"format": ckpt_mod.FORMAT, "version": ckpt_mod.VERSION, "model": self.model.state_dict(),
                 "ema": self.ema.state_dict() if self.ema is not None else None, "config": self.cfg,
                 "position": dict(self.position)}
        return ckpt_mod.save_checkpoint(state, self.work_dir / "model_final.pth")

    # ------------------------------------------------------------------ step
    def _first_bad(self, tensors) -> str | None:
        """Name of the first parameter whose tensor in ``tensors`` ((param, tensor) pairs) is non-finite."""
        pairs = [(p, t) for p, t in tensors if t is not None]
        if not pairs:
            return None
        # One fused pass first: a tensor with a NaN or an infinity has a non-finite norm, so finite
        # norms clear them all; only when one is not (or a norm overflowed) is each tensor looked at.
        norms = torch._foreach_norm([t.detach() for _, t in pairs])
        if bool(torch.isfinite(torch.stack(norms)).all()):
            return None
        ok = torch.stack([torch.isfinite(t.detach()).all() for _, t in pairs])
        if bool(ok.all()):
            return None
        p = pairs[int((~ok).nonzero()[0])][0]
        return self._param_names.get(id(p), f"<parameter of shape {tuple(p.shape)}>")

    def _split_clip(self, batch: dict, stage: str) -> tuple[list, list]:
        """(warm-up frames, supervised frames) of a batch: W and S frame batches (B, ...).

        Each supervised frame t also gets ``clip_history``: the clip's frames 0..t (warm-up
        frames included) of ``HISTORY_KEYS``, (B, t + 1, ...) views, for losses that count
        what the clip has seen so far (``model.loss.region: observed``).
        """
        if self.clip_frames(stage) is None:
            return [], [batch]
        T, W = clip_length(batch), self.warmup_frames(stage)
        if T != W + self.supervised_frames(stage):
            word = "shorter than" if T < W + self.supervised_frames(stage) else "longer than"
            raise ValueError(f"stage {stage}: a clip of {T} frames is {word} {self._clip_keys(stage)}")
        frames = [frame_of(batch, t, T) for t in range(T)]
        keys = [k for k in HISTORY_KEYS if isinstance(batch.get(k), torch.Tensor)]
        for t in range(W, T):
            if keys:
                frames[t]["clip_history"] = {k: batch[k][:, :t + 1] for k in keys}
        return frames[:W], frames[W:]

    def _step(self, batch: dict, stage: str, where: str) -> dict:
        warm, frames = self._split_clip(batch, stage)
        T = len(frames)
        state = run_warmup(self.model, warm, lambda: autocast_context(self.device, self.tcfg["amp"]))
        sums: dict = {}
        bad_loss = None
        for t, frame in enumerate(frames):
            sync = contextlib.nullcontext()
            if self.ctx.enabled and t < T - 1:
                sync = self.ddp.no_sync()
            with sync:
                with autocast_context(self.device, self.tcfg["amp"]):
                    outputs, state = self.ddp(frame, state)
                    losses, state = self.model.losses(outputs, frame, state)
                loss = losses["loss"]
                if bad_loss is None and not bool(torch.isfinite(loss.detach()).all()):
                    bad_loss = f"frame {t}: " + ", ".join(f"{k}={float(v.detach()):.4g}" for k, v in losses.items())
                # Back-propagated even when non-finite, so that every DDP rank joins the same reductions.
                (loss / T).backward()
            state = self.model.detach_state(state)
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach()) / T
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        bad_grad = self._first_bad((p, p.grad) for p in params)
        loss_flag, grad_flag = dist_mod.any_rank([bad_loss is not None, bad_grad is not None], self.ctx)
        nf = self.tcfg["nonfinite"]
        if loss_flag or grad_flag:
            what = f"non-finite {'loss' if loss_flag else 'gradient'} at {where}"
            detail = "; ".join(x for x in (
                f"loss {bad_loss}" if bad_loss else None,
                f"first parameter with a non-finite gradient: {bad_grad}" if bad_grad else None) if x)
            self._consecutive_skips += 1
            if nf["action"] != "skip":
                raise ckpt_mod.NonFiniteError(f"{what} ({detail or 'on another rank'}); stopping "
                                              "(train.nonfinite.action=skip skips such steps)")
            if self._consecutive_skips > int(nf["max_consecutive_skips"]):
                raise ckpt_mod.NonFiniteError(
                    f"{what} ({detail or 'on another rank'}): {self._consecutive_skips} non-finite steps in a row, "
                    f"more than train.nonfinite.max_consecutive_skips={nf['max_consecutive_skips']}; stopping")
            if self.logger is not None:
                self.logger.message(f"[sgetaichi] skipping the step: {what} ({detail or 'on another rank'})")
            self.optimizer.zero_grad(set_to_none=True)
            self.scheduler.step()   # the schedule follows the iteration count, skipped or not
            sums["skipped"] = 1.0
            return sums
        self._consecutive_skips = 0
        if self.tcfg["grad_clip"]:
            sums["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(params, float(self.tcfg["grad_clip"]),
                                                                     foreach=True))
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        bad_param = self._first_bad((p, p) for p in params)
        if bad_param is not None:
            raise ckpt_mod.NonFiniteError(
                f"parameter {bad_param} is non-finite after the optimiser step of {where} (finite gradients: the "
                "update itself diverged, e.g. too high a train.optimizer.lr); nothing of this step was saved")
        self.scheduler.step()
        if self.ema is not None:
            self.ema.update(self.model)
        if nf["action"] == "skip":
            sums["skipped"] = 0.0
        return sums

    # ------------------------------------------------------------------- run
    def run(self, stop_after: int | None = None) -> list[dict]:
        """Train the remaining stages; returns the per-step (rank-local) loss dicts of this call.

        ``stop_after`` ends the call after that many optimiser steps, as if the job
        were killed right after its last checkpoint (checkpointing is not forced).
        """
        history: list[dict] = []
        if self.position.get("done"):
            # Killed between the last checkpoint and the weights-only file: write it now.
            if self.ctx.is_main and not (self.work_dir / "model_final.pth").is_file():
                self.save_final()
            return history
        resume_step = self.position["global_step"] if self._ckpt is not None else None
        if self.ctx.is_main:
            self.work_dir.mkdir(parents=True, exist_ok=True)
            (self.work_dir / "config.yaml").write_text(config_mod.dump(self.cfg))
        self.logger = TrainLogger(self.work_dir, self.ctx.is_main, resume_step,
                                  self.tcfg["tensorboard"], self.tcfg["progress"])
        try:
            history = self._run(stop_after)
        finally:
            self.logger.close()
        return history

    def _run(self, stop_after):
        history: list[dict] = []
        offset = 0
        bs = int(self.tcfg["batch_size"])
        for si, stage in enumerate(self.stages):
            ds, sampler, loader, per_epoch, total = self._stage_data(stage)
            if si < self.position["stage_index"]:
                offset += total
                continue
            lr_scale = float(self.tcfg["multi"]["lr_scale"]) if stage == "multi" else 1.0
            self.optimizer = build_optimizer(self.model, self.tcfg["optimizer"], lr_scale)
            self.scheduler = build_scheduler(self.optimizer, total, self.tcfg["schedule"])
            start, order = 0, None
            ck, self._ckpt = self._ckpt, None
            if ck is not None and si == self.position["stage_index"]:
                start = int(self.position["iteration"])
                if start >= total:  # the checkpoint closed this stage: the next starts fresh
                    offset += total
                    continue
                self.optimizer.load_state_dict(ck["optimizer"])
                self.scheduler.load_state_dict(ck["scheduler"])
                order = self.position.get("sampler_order")
            self.logger.start_stage(stage, total, start)
            it = start
            while it < total:
                epoch, pos = divmod(it, per_epoch)
                sampler.set_epoch(epoch, start=pos * bs, order=order)
                order = None
                if hasattr(ds, "set_epoch"):
                    ds.set_epoch(epoch)
                t_last = time.perf_counter()
                for batch in loader:
                    batch = to_device(batch, self.device)
                    lr = self.optimizer.param_groups[-1]["lr"]   # the rate this step uses
                    losses = self._step(batch, stage, f"stage {stage} iteration {it} (epoch {epoch})")
                    frames = batch_size(batch) * (self.clip_frames(stage) or 1)
                    now = time.perf_counter()
                    sps = frames * self.ctx.world_size / max(now - t_last, 1e-9)
                    t_last = now
                    history.append(losses)
                    it += 1
                    gstep = offset + it
                    self.position = {"stage_index": si, "iteration": it, "global_step": gstep, "done": False}
                    self.logger.step(losses["loss"], lr, sps)
                    if it % int(self.tcfg["log_interval"]) == 0 or it == total:
                        self.logger.log(gstep, stage, epoch, it, lr, sps, dist_mod.mean_scalars(losses, self.ctx))
                    last = it == total
                    if last or it % int(self.tcfg["checkpoint_interval"]) == 0:
                        mid_epoch = it % per_epoch != 0
                        self._save(stage, it, it // per_epoch, sampler.order if mid_epoch else None, gstep,
                                   last and si == len(self.stages) - 1)
                    if stop_after is not None and len(history) >= stop_after:
                        return history
                    if last:
                        break
            offset += total
        self.position["done"] = True
        self.logger.close_bar()
        self.save_final()
        if self.tcfg["eval_at_end"]:
            results = evaluate_config(self.cfg, self.eval_model(), self.comp, self.ctx, self.class_table)
            if self.ctx.is_main:
                import json

                from sgetaichi import provenance

                results = {**results, "provenance": self.provenance or provenance.collect()}
                (self.work_dir / "results.json").write_text(json.dumps(results, indent=2, default=str))
                self.logger.log_eval(self.position["global_step"], results)
        return history

    def eval_model(self) -> torch.nn.Module:
        """The weights to evaluate: the EMA copy when there is one."""
        return self.ema.module if self.ema is not None else self.model
