"""A whole synthetic dataset on disk: generate every scene of a preset and write it in a real layout.

What ``tools/make_synthetic.py`` does: the nuScenes / Occ3D-nuScenes layout
(optionally with the prepared info files, so that readers need no devkit) or
the Occ3D-Waymo / TrackOcc layout, and ``<out>/synthetic_meta.json`` (preset,
seed, scene counts, seconds, bytes) beside it, written last: its presence marks
a finished dataset.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time

from ..errors import DatasetError

META_FILE = "synthetic_meta.json"


def disk_size(root: str) -> int:
    """Bytes of all files under ``root``."""
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(root) for f in fs)


def write_synthetic_dataset(preset_name: str, fmt: str, out: str, seed: int = 0, overrides: dict | None = None,
                            version: str = "v1.0-trainval", jpeg_quality: int = 92, write_info: bool = False,
                            quiet: bool = False) -> dict:
    """Generate the preset's scenes (``overrides``: Preset fields) and write them to ``out``; the meta dict.

    Args:
        preset_name: "test", "tiny" or "full" (:mod:`.presets`).
        fmt: "nuscenes" or "waymo".
        out: the dataset root; must be absent or empty (nothing already there is overwritten).
        write_info: nuScenes only: also ``<out>/sgetaichi_infos_{split}.json`` (needs the devkit).
    Needs ``engine.init`` first (the ray casting runs on the engine's arch).
    """
    from tqdm import tqdm

    from ..formats import NuScenesWriter, WaymoWriter
    from .generate import generate
    from .presets import get_preset

    if fmt not in ("nuscenes", "waymo"):
        raise DatasetError(f"format must be 'nuscenes' or 'waymo', got {fmt!r}")
    preset = get_preset(preset_name, dataset=fmt, **(overrides or {}))
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
        raise DatasetError(f"{out} is not an empty folder; choose a new one (nothing there is overwritten)")
    writer = NuScenesWriter(out, version, jpeg_quality) if fmt == "nuscenes" else WaymoWriter(out, jpeg_quality)
    total = (preset.num_train + preset.num_val) * preset.frames
    bar = tqdm(total=total, unit="frame", desc=f"{preset_name}/{fmt}", disable=quiet)

    def progress(*_a, **_k):
        bar.update(1)

    t0 = time.time()
    counts: dict = {}
    for split, scene in generate(preset, seed, progress=progress):
        writer.add_scene(scene, split)
        counts[split] = counts.get(split, 0) + 1
        bar.set_postfix_str(f"{split} {scene.name}")
    writer.close()
    bar.close()
    if write_info and fmt == "nuscenes":
        from ..nuscenes_infos import prepare_nuscenes

        prepare_nuscenes(out, version, os.path.join(out, "sgetaichi_infos_{split}.json"), quiet=True)
    meta = {"preset": dataclasses.asdict(preset), "format": fmt, "seed": seed,
            "scenes": counts, "frames_per_scene": preset.frames, "seconds": round(time.time() - t0, 2),
            "bytes": disk_size(out)}
    with open(os.path.join(out, META_FILE), "w") as fh:
        json.dump(meta, fh, indent=1)
    return meta
