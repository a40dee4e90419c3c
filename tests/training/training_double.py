"""A tiny real model and dataset with the interfaces of sgetaichi.models / sgetaichi.data.

The loops are tested against these so that their tests do not depend on (or pay
for) the real network. The model is a small conv "backbone" over the images, a
recurrent memory carried in the state (reset where ``is_first``), dropout (so
that resume must restore the RNG), and per-voxel class logits.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import Dataset

from sgetaichi.classes import get_table
from sgetaichi.training import Components

GRID = (8, 8, 2)
GRID_RANGE = (-3.2, -3.2, -1.0, 3.2, 3.2, 0.6)
VOXEL = 0.8
N_CAM, H, W = 2, 8, 12

DEFAULTS = {"hidden": 6, "dropout": 0.1, "memory": {"decay": 0.5}}


class DoubleModel(nn.Module):
    def __init__(self, cfg: dict, class_table):
        super().__init__()
        self.num_classes = class_table.num_classes
        self.things = torch.tensor(class_table.thing_classes)
        h = int(cfg["hidden"])
        self.backbone = nn.Conv2d(3, h, 3, padding=1)
        self.head = nn.Linear(h, self.num_classes * int(np.prod(GRID)))
        self.bias = nn.Parameter(torch.zeros(self.num_classes, *GRID))
        self.unused = nn.Linear(2, 2)   # never used: DDP must cope (find_unused_parameters)
        self.dropout = float(cfg["dropout"])
        self.decay = float(cfg["memory"]["decay"])
        # A private generator outside the state dict (like a loss's point sampler): resume must restore it.
        self._loss_gen = torch.Generator().manual_seed(0)

    def _memory(self, batch, state):
        """The "encoder": image features folded into the carried memory (B, hidden)."""
        imgs = batch["images"].float()
        B = imgs.shape[0]
        feats = self.backbone(imgs.flatten(0, 1)).relu().mean((2, 3)).view(B, N_CAM, -1).mean(1)
        mem = torch.zeros_like(feats) if state is None else state["mem"]
        mem = torch.where(batch["is_first"].view(B, 1).bool(), torch.zeros_like(mem), mem)
        return self.decay * mem + F.dropout(feats, self.dropout, self.training)

    def forward(self, batch, state=None):
        mem = self._memory(batch, state)
        logits = self.head(mem).view(mem.shape[0], self.num_classes, *GRID) + self.bias
        return {"logits": logits}, {"mem": mem}

    def warmup(self, batch, state=None):
        """Encoder only (no head, no loss): the state update of a warm-up frame."""
        return {"mem": self._memory(batch, state)}

    def losses(self, outputs, batch, state):
        target = batch["semantics"].long().clone()
        target[batch["mask_camera"] == 0] = 255
        keep = torch.rand(target.shape, generator=self._loss_gen) < 0.7   # random voxel subset
        target[~keep] = 255
        ce = F.cross_entropy(outputs["logits"].float(), target, ignore_index=255)
        return {"loss": ce, "loss_ce": ce.detach()}, state

    def predict(self, outputs, state):
        sem = outputs["logits"].argmax(1)
        thing = torch.isin(sem, self.things.to(sem.device))
        return {"semantics": sem, "instances": torch.where(thing, sem + 1, torch.zeros_like(sem))}, state

    def detach_state(self, state):
        return {k: v.detach() for k, v in state.items()}

    def param_groups(self, lr, backbone_lr, weight_decay):
        bb = list(self.backbone.parameters())
        ids = {id(p) for p in bb}
        rest = [p for p in self.parameters() if id(p) not in ids]
        return [{"params": bb, "lr": backbone_lr, "weight_decay": weight_decay},
                {"params": rest, "lr": lr, "weight_decay": weight_decay}]


def build_model(model_cfg, class_table):
    return DoubleModel(model_cfg, class_table)


class DoubleDataset(Dataset):
    """``num_scenes`` scenes of ``frames`` frames; a moving blob of class "car" over a road."""

    class_table = get_table("occ3d_nuscenes")
    grid_range = GRID_RANGE
    voxel_size = VOXEL

    def __init__(self, split, clip_len=None, num_scenes=3, frames=4, seed=0):
        self.split, self.clip_len, self.frames_per_scene = split, clip_len, frames
        self.seed = seed + (0 if split == "train" else 100)
        self.scenes = [f"{split}-{s}" for s in range(num_scenes)]
        self.keys = [(s, f) for s in range(num_scenes) for f in range(frames)]
        self.clips = [(s, f) for s in range(num_scenes) for f in range(frames - (clip_len or 1) + 1)]

    def __len__(self):
        return len(self.clips) if self.clip_len else len(self.keys)

    def frame(self, s, f):
        g = torch.Generator().manual_seed(self.seed * 1000 + s * 50 + f)
        table = self.class_table
        sem = torch.full(GRID, table.free_class, dtype=torch.uint8)
        sem[:, :, 0] = table.id_of("driveable_surface")
        x = (s + f) % (GRID[0] - 2)
        sem[x:x + 2, 3:5, 1] = table.id_of("car")
        inst = torch.zeros(GRID, dtype=torch.int64)
        inst[x:x + 2, 3:5, 1] = 1
        images = torch.rand(N_CAM, 3, H, W, generator=g) * 0.1
        images[:, 0] += x / GRID[0]   # the images tell where the car is
        eye = torch.eye(4, dtype=torch.float64)
        return {"images": images, "intrinsics": torch.eye(3).expand(N_CAM, 3, 3).clone(),
                "cam_to_ego": eye.expand(N_CAM, 4, 4).clone(), "ego_to_global": eye.clone(),
                "ego_motion": eye.clone(), "is_first": torch.tensor(f == 0),
                "semantics": sem, "instances": inst,
                "mask_camera": torch.ones(GRID, dtype=torch.uint8), "mask_lidar": torch.ones(GRID, dtype=torch.uint8),
                "scene": self.scenes[s], "scene_index": s, "frame_index": f, "sample_token": f"tok{s}_{f}"}

    def __getitem__(self, i):
        if not self.clip_len:
            return self.frame(*self.keys[i])
        s, f = self.clips[i]
        items = [self.frame(s, f + t) for t in range(self.clip_len)]
        out = {}
        for k in items[0]:
            vals = [it[k] for it in items]
            out[k] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else vals
        return out


def build_dataset(format, root, split, image_size=None, clip_len=None, num_scenes=3, frames=4):
    return DoubleDataset(split, clip_len, num_scenes, frames)


def collate(items):
    out = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        if isinstance(vals[0], torch.Tensor):
            out[k] = torch.stack(vals)
        elif isinstance(vals[0], (int, float)):
            out[k] = torch.tensor(vals)
        else:
            out[k] = vals
    return out


COMPONENTS = Components(build_model, build_dataset, collate, DEFAULTS)


def base_config(**train):
    """A validated config for the double, with short stages."""
    from sgetaichi.config import TRAIN_DEFAULTS, merge, validate

    raw = {"data": {"format": "nuscenes", "root": "unused", "val": {"num_scenes": 2}},
           "train": merge({"single": {"epochs": 1}, "multi": {"epochs": 1, "clip_len": 2},
                           "schedule": {"warmup_iters": 2}, "log_interval": 1, "checkpoint_interval": 2,
                           "tensorboard": False, "progress": False}, train),
           "eval": {"progress": False}}
    assert set(raw["train"]) <= set(TRAIN_DEFAULTS)
    return validate(raw, DEFAULTS, build_dataset)
