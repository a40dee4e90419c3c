"""Scene generation: town, motion, sensors and ground truth put together into SceneRecords.

``build_scene`` makes the world of one scene (deterministic in preset, seed and
scene index); ``render_frame`` turns it into one keyframe; ``generate_scene``
does all keyframes; ``generate`` yields the train and val splits.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from ...classes import get_table
from ..records import FrameRecord, ObjectBox, SceneRecord
from .kinds import class_lut, thing_kinds
from .motion import footprints, plan_ego, spawn_traffic
from .presets import Preset, get_preset
from .raycast import camera_mask_rays, cast_rays, cull_by_range, lidar_sweep, mask_rays, render_camera
from .rig import LIDARS, camera_rig, lidar_to_ego
from .town import build_town
from .voxelize import observe, voxelize
from .world import SceneWorld, ego_matrix, frame_world

KEYFRAME_DT = 0.5            # seconds: 2 Hz keyframes as nuScenes
BOX_RADIUS = 60.0            # metres: things annotated within this distance of the ego
KEEP_RADIUS = 130.0          # metres: objects farther from the ego are left out of a frame
_T0_US = 1_533_151_603_000_000


def _rng(seed: int, scene_index: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(scene_index), int(stream)])


def build_scene(preset, scene_index: int, seed: int) -> SceneWorld:
    """The world of scene ``scene_index`` under ``seed``: town, ego track, traffic."""
    preset = get_preset(preset)
    rng = _rng(seed, scene_index, 0)
    layout, ground, origin, res, static, ids = build_town(preset, rng)
    times = np.arange(preset.frames) * KEYFRAME_DT
    ego, stops = plan_ego(layout, float(times[-1]), rng)
    movers = spawn_traffic(layout, ego, stops, times, preset, rng, ids, footprints(static))
    az, el = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(35, 65))
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return SceneWorld(ground, origin, res, static + movers, ego, times, sun,
                      info={"stops": len(stops), "static": len(static), "moving": len(movers), "layout": layout})


@lru_cache(maxsize=4)
def _mask_rays(preset: Preset):
    """The rig's mask rays (fixed in the ego frame): LiDAR (R, 3) ego directions, and per camera
    (origin (3,), directions (R_c, 3)). Cached: they cost more to build than to cast."""
    L = lidar_to_ego(preset.dataset)
    spec = LIDARS[preset.dataset]
    gr, vs = preset.grid_range, preset.voxel_size
    lid = mask_rays(gr, vs, L[2, 3], preset.mask_lidar_density, spec["elev"][1]) @ L[:3, :3].T
    cams = tuple((c.cam_to_ego[:3, 3].copy(), camera_mask_rays(c, gr, vs, preset.mask_lidar_density))
                 for c in camera_rig(preset.dataset, preset.image_size))
    return np.ascontiguousarray(lid, dtype=np.float32), cams


def _masks(preset: Preset, fw, occ, L):
    spec = LIDARS[preset.dataset]
    gr, vs = preset.grid_range, preset.voxel_size
    d, cams = _mask_rays(preset)
    hit = cast_rays(fw, L[:3, 3], d, spec["max_range"], prims=cull_by_range(fw, L[:3, 3], spec["max_range"]))
    # a ray without a return marks nothing; one with a return stops at its first occupied voxel
    # (or one voxel past the surface it hit, should that surface be too thin to occupy a voxel)
    tmax = np.where(np.isfinite(hit["t"]), hit["t"] + vs, -1.0)
    mask_lidar = observe(occ, L[:3, 3], d, tmax, gr, vs)
    cam = np.zeros_like(mask_lidar)
    for origin, dirs in cams:
        observe(occ, origin, dirs, 1e6, gr, vs, mask=cam)
    return mask_lidar, (cam & mask_lidar).astype(np.uint8)


def render_frame(preset, scene: SceneWorld, index: int, seed: int = 0, scene_index: int = 0) -> FrameRecord:
    """Keyframe ``index`` of ``scene``: images, LiDAR, GT voxels, masks and boxes."""
    preset = get_preset(preset)
    table = preset.class_table
    lut, things = class_lut(table), thing_kinds(table)
    free = get_table(table).free_class
    t = float(scene.times[index])
    fw = frame_world(scene, t, keep_radius=KEEP_RADIUS)
    gr, vs = preset.grid_range, preset.voxel_size
    prim, kind = voxelize(fw, gr, vs, things, preset.voxel_subsamples)
    occ = kind >= 0
    sem = np.full(kind.shape, free, np.uint8)
    sem[occ] = lut[kind[occ]]
    inst = np.zeros(kind.shape, np.uint16)
    thing_vox = (prim >= 0) & things[np.clip(kind, 0, None)] & occ
    obj_ids = np.array([o.instance_id for o in scene.objects], np.int64)
    inst[thing_vox] = obj_ids[fw.prim_i[prim[thing_vox], 2]]

    cameras = camera_rig(preset.dataset, preset.image_size)
    L = lidar_to_ego(preset.dataset)
    spec = LIDARS[preset.dataset]
    pts, hit_ids, _ = lidar_sweep(fw, L, spec["beams"], preset.lidar_azimuths, spec["elev"], spec["max_range"])
    mask_lidar, mask_camera = _masks(preset, fw, occ, L)
    noise_seeds = _rng(seed, scene_index, 1000 + index).integers(0, 2 ** 31, len(cameras))
    images = [render_camera(fw, c, seed=int(s))["rgb"] for c, s in zip(cameras, noise_seeds)]

    # boxes of the thing objects near the ego, global frame
    pt_obj = np.where(hit_ids >= 0, fw.prim_i[np.clip(hit_ids, 0, None), 2], -1)
    counts = np.bincount(pt_obj[pt_obj >= 0], minlength=len(scene.objects))
    ego_xy = scene.ego.pose(t)[:2]
    boxes = []
    for oi, obj in enumerate(scene.objects):
        if not things[obj.kind]:
            continue
        x, y, yaw = obj.track.pose(t)
        if np.hypot(x - ego_xy[0], y - ego_xy[1]) > BOX_RADIUS:
            continue
        c, size = obj.local_bbox()
        cy, sy = np.cos(yaw), np.sin(yaw)
        centre = np.array([x + cy * c[0] - sy * c[1], y + sy * c[0] + cy * c[1], c[2]])
        v = obj.track.velocity(t) if obj.moving else np.zeros(2)
        boxes.append(ObjectBox(int(obj.instance_id), int(lut[obj.kind]), centre,
                               np.array([size[1], size[0], size[2]]), float(np.arctan2(sy, cy)),
                               np.array([v[0], v[1], 0.0]), int(counts[oi])))
    return FrameRecord(index=index, timestamp_us=_T0_US + scene_index * 3_600_000_000 + int(round(t * 1e6)),
                       ego_to_global=ego_matrix(scene.ego.pose(t)), images=images, lidar_points=pts,
                       semantics=sem, instances=inst, mask_lidar=mask_lidar, mask_camera=mask_camera, boxes=boxes)


def _progress_fn(progress, total):
    if progress is True:
        from tqdm import tqdm
        bar = tqdm(total=total, unit="frame")
        return bar.update, bar.close
    if progress is None or progress is False:
        return (lambda n=1: None), (lambda: None)
    return progress, (lambda: None)


def scene_name(scene_index: int) -> str:
    return f"scene-{scene_index + 1:04d}"


def generate_scene(preset, scene_index: int, seed: int, progress=None) -> SceneRecord:
    """One scene as a SceneRecord.

    Args:
        preset: a preset name or Preset (see presets.get_preset for overrides).
        scene_index: 0-based; scenes of one seed differ by index.
        seed: everything is a function of (preset, seed, scene_index).
        progress: None, True (a tqdm bar) or a callable given 1 per finished frame.
    """
    preset = get_preset(preset)
    scene = build_scene(preset, scene_index, seed)
    step, close = _progress_fn(progress, preset.frames)
    frames = []
    for k in range(preset.frames):
        frames.append(render_frame(preset, scene, k, seed, scene_index))
        step(1)
    close()
    info = scene.info
    return SceneRecord(name=scene_name(scene_index), cameras=camera_rig(preset.dataset, preset.image_size),
                       lidar_to_ego=lidar_to_ego(preset.dataset), frames=frames, class_table=preset.class_table,
                       grid_range=tuple(preset.grid_range), voxel_size=float(preset.voxel_size),
                       description=f"synthetic town, preset {preset.name}, seed {seed}, {info['static']} static "
                                   f"and {info['moving']} moving objects, {info['stops']} stop(s)")


def generate(preset, seed: int, progress=None):
    """Yield (split, SceneRecord) for the preset's train scenes, then its val scenes."""
    preset = get_preset(preset)
    total = (preset.num_train + preset.num_val) * preset.frames
    step, close = _progress_fn(progress, total)
    try:
        for i in range(preset.num_train + preset.num_val):
            yield ("train" if i < preset.num_train else "val"), generate_scene(preset, i, seed, progress=step)
    finally:
        close()
