"""Generation presets: plain frozen dataclasses, overridable field by field.

A preset fixes everything that shapes the generated data (how many scenes,
frames, image and grid size, the sensor rig, the class table); the seed
fixes the rest. ``get_preset("tiny", dataset="waymo", image_size=(320, 160))``
returns a copy with the Waymo rig / class table and the overrides applied.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace


@dataclass(frozen=True)
class Preset:
    name: str
    num_train: int                      # scenes in the train split
    num_val: int                        # scenes in the held-out val split
    frames: int                         # keyframes per scene (2 Hz)
    image_size: tuple = (256, 112)      # (width, height) pixels, every camera
    grid_range: tuple = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)   # metres, ego frame
    voxel_size: float = 0.4
    dataset: str = "nuscenes"           # "nuscenes" (6 cams, Occ3D-nuScenes) or "waymo" (5 cams)
    lidar_azimuths: int = 1084          # points per beam per sweep (the beam count is the rig's)
    # Occ3D masks come from LiDAR accumulated over a whole sequence; a dense virtual ray set from
    # the roof stands in for that accumulation: rays per voxel size, on the ground and at the grid's edge;
    # the camera masks use the same density inside each camera's field of view
    mask_lidar_density: float = 2.0
    voxel_subsamples: int = 2           # per axis: a voxel is occupied if any sub-point is inside
    block_size: float = 70.0            # metres between parallel road centre lines
    town_blocks: int = 5                # blocks per side of the town
    traffic: float = 1.0                # scales the number of moving objects

    @property
    def grid_shape(self) -> tuple:
        r, v = self.grid_range, self.voxel_size
        return tuple(int(round((r[i + 3] - r[i]) / v)) for i in range(3))

    @property
    def class_table(self) -> str:
        return "occ3d_waymo" if self.dataset == "waymo" else "occ3d_nuscenes"


PRESETS = {
    # seconds: CI and unit tests
    "test": Preset("test", num_train=1, num_val=1, frames=4, image_size=(96, 48),
                   grid_range=(-16.0, -16.0, -1.0, 16.0, 16.0, 5.4), voxel_size=0.8,
                   lidar_azimuths=360, town_blocks=3),
    # minutes on 2 cores: a CPU training run with a held-out split; 384x168 rather than 256x112
    # (the same labels; the measurement: docs/results_levers.md, "A larger image")
    "tiny": Preset("tiny", num_train=8, num_val=2, frames=40, image_size=(384, 168),
                   voxel_size=0.8, lidar_azimuths=720),
    # nuScenes-sized images and the full Occ3D grid
    "full": Preset("full", num_train=8, num_val=2, frames=40, image_size=(1600, 900),
                   voxel_size=0.4, lidar_azimuths=1084),
}


def get_preset(name, dataset: str | None = None, **overrides) -> Preset:
    """The preset called ``name`` (or a Preset passed through), with ``dataset`` and overrides applied.

    Raises:
        KeyError: unknown preset name or override field.
        ValueError: a bad dataset name, image size or grid.
    """
    if isinstance(name, Preset):
        p = name
    else:
        try:
            p = PRESETS[name]
        except KeyError:
            raise KeyError(f"unknown synthetic preset {name!r}; known: {sorted(PRESETS)}") from None
    known = {f.name for f in fields(Preset)}
    bad = sorted(set(overrides) - known)
    if bad:
        raise KeyError(f"get_preset: unknown override(s) {bad}; known fields: {sorted(known)}")
    if dataset is not None:
        overrides["dataset"] = dataset
    if "image_size" in overrides:
        overrides["image_size"] = tuple(int(v) for v in overrides["image_size"])
    if "grid_range" in overrides:
        overrides["grid_range"] = tuple(float(v) for v in overrides["grid_range"])
    p = replace(p, **overrides)
    if p.dataset not in ("nuscenes", "waymo"):
        raise ValueError(f"get_preset: dataset must be 'nuscenes' or 'waymo', got {p.dataset!r}")
    w, h = p.image_size
    if w < 8 or h < 8:
        raise ValueError(f"get_preset: image_size must be at least 8 x 8, got {p.image_size}")
    r = p.grid_range
    if p.voxel_size <= 0 or any(r[i + 3] <= r[i] for i in range(3)):
        raise ValueError(f"get_preset: bad grid_range {r} / voxel_size {p.voxel_size}")
    if p.frames < 1 or p.num_train < 0 or p.num_val < 0:
        raise ValueError(f"get_preset: frames must be >= 1 and scene counts >= 0, got {p}")
    return p
