"""The synthetic driving world: procedural towns, traffic, ray-cast cameras and LiDAR, Occ3D-style GT.

Public API:
    PRESETS, Preset, get_preset          generation presets (plain data)
    generate_scene(preset, i, seed)      one SceneRecord
    generate(preset, seed)               (split, SceneRecord) for train then val
    build_scene / render_frame           the world of a scene / one of its keyframes
    frame_world, render_camera, cast_rays, lidar_sweep, voxelize, observe   the pieces
    class_lut, thing_kinds, KIND         the one mapping from world kinds to class tables
"""
from .generate import build_scene, generate, generate_scene, render_frame, scene_name
from .kinds import KIND, KIND_NAMES, class_lut, thing_kinds
from .presets import PRESETS, Preset, get_preset
from .raycast import GROUND, NOTHING, camera_depth_at, cast_rays, lidar_sweep, render_camera
from .rig import camera_rig, lidar_to_ego
from .voxelize import observe, voxelize
from .world import FrameWorld, SceneWorld, Track, WorldObject, frame_world

__all__ = [
    "PRESETS", "Preset", "get_preset", "generate_scene", "generate", "build_scene", "render_frame", "scene_name",
    "KIND", "KIND_NAMES", "class_lut", "thing_kinds", "GROUND", "NOTHING", "cast_rays", "lidar_sweep",
    "render_camera", "camera_depth_at", "camera_rig", "lidar_to_ego", "observe", "voxelize", "FrameWorld", "SceneWorld", "Track",
    "WorldObject", "frame_world",
]
