"""A tiny hand-built scene for model tests: two cameras, a road layer and one car box."""
from __future__ import annotations

import copy
import math

import torch

from sgetaichi.classes import OCC3D_NUSCENES

TABLE = OCC3D_NUSCENES

# A very small model: 16 x 16 x 4 grid at 1 m, 8-channel features.
TINY_CFG = {
    "grid": {"pc_range": [-8.0, -8.0, -1.0, 8.0, 8.0, 3.0], "voxel_size": 1.0},
    "backbone": {"type": "resnet_tiny", "widths": [8, 8, 16, 16]},
    "neck": {"channels": 16},
    "lifting": {"depth_bins": 8, "depth_min": 1.0, "depth_max": 12.0, "context_channels": 8, "mid_channels": 16},
    "pyramid": {"blocks": [1, 1, 1], "channels": [8, 8, 16], "strides": [1, 2, 2], "out_channels": 16},
    "encoder": {"dim": 16, "coarse": {"num_queries": 8}, "fine": {"num_queries": 64},
                "point_transformer": {"layers": 1, "dim": 16, "heads": 2, "window": 32, "deform_points": 2,
                                      "ffn_ratio": 1.0}},
    "splat": {"embed_dim": 8},
    "fusion": {"channels": 16, "mid_channels": 8},
    "decoder": {"layers": 2, "dim": 16, "heads": 2, "instance_queries": 6, "semantic_queries": 4,
                "deform_points": 2, "ffn_ratio": 1.0},
    "loss": {"num_points": 256},
}


def tiny_cfg(**overrides) -> dict:
    cfg = copy.deepcopy(TINY_CFG)
    for k, v in overrides.items():
        cfg.setdefault(k, {}).update(v)
    return cfg


def cam_to_ego(yaw: float, height: float = 1.5) -> torch.Tensor:
    """A camera at the ego origin looking along ego yaw (OpenCV axes)."""
    base = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    m = torch.eye(4, dtype=torch.float64)
    m[:3, :3] = rz @ base
    m[2, 3] = height
    return m


def make_batch(b: int = 1, h: int = 64, w: int = 128, shape=(16, 16, 4), car_x: int = 10, frame: int = 0,
               seed: int = 0) -> dict:
    """One frame for B sequences: images with a bright car region, road at z=1, a car (instance 1)."""
    g = torch.Generator().manual_seed(seed)
    n = 2
    road, car, free = TABLE.id_of("driveable_surface"), TABLE.id_of("car"), TABLE.free_class
    sem = torch.full((b, *shape), free, dtype=torch.long)
    sem[:, :, :, 0] = road
    inst = torch.zeros((b, *shape), dtype=torch.long)
    sem[:, car_x:car_x + 3, 7:10, 1:3] = car
    inst[:, car_x:car_x + 3, 7:10, 1:3] = 1
    images = torch.rand(b, n, 3, h, w, generator=g) * 0.2
    images[:, 0, 0, h // 2:, w // 3: 2 * w // 3] = 0.9  # the car seen by the front camera
    k = torch.tensor([[w / 2.0, 0, w / 2.0], [0, w / 2.0, h / 2.0], [0, 0, 1.0]], dtype=torch.float32)
    intr = k.expand(b, n, 3, 3).clone()
    c2e = torch.stack([cam_to_ego(0.0), cam_to_ego(math.pi)]).float().expand(b, n, 4, 4).clone()
    depth = torch.zeros(b, n, h, w)
    depth[:, :, h // 2:, :] = torch.linspace(12, 2, h - h // 2)[:, None]
    return {
        "images": images, "intrinsics": intr, "cam_to_ego": c2e,
        "ego_to_global": torch.eye(4, dtype=torch.float64).expand(b, 4, 4).clone(),
        "ego_motion": torch.eye(4, dtype=torch.float64).expand(b, 4, 4).clone(),
        "is_first": torch.full((b,), frame == 0, dtype=torch.bool),
        "lidar_depth": depth, "semantics": sem, "instances": inst,
        "mask_camera": torch.ones((b, *shape), dtype=torch.bool), "mask_lidar": torch.ones((b, *shape), dtype=torch.bool),
        "scene": ["synthetic"] * b, "frame_index": torch.full((b,), frame, dtype=torch.long),
    }


class SceneFrames:
    """Two frames of one scene from :func:`make_batch`, as unbatched dataset items (a dataset double)."""

    table = TABLE

    def __init__(self):
        self.items = []
        for f in range(2):
            b = make_batch(1, frame=f, seed=f)
            self.items.append({k: (v[0] if isinstance(v, (torch.Tensor, list)) else v) for k, v in b.items()})

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]

    def scenes(self):
        return [("synthetic", list(range(len(self.items))))]
