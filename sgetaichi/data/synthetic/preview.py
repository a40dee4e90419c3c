"""A quick picture of one generated keyframe: the camera images and bird's-eye views of the GT.

For looking at the generator's output while developing it (tools/show_sample.py is the
reader-side picture). ``python -m sgetaichi.data.synthetic.preview --preset test --out x.png``.
"""
from __future__ import annotations

import argparse

import numpy as np

from ...classes import get_table


def bev(semantics: np.ndarray, table: str, mask: np.ndarray | None = None) -> np.ndarray:
    """(X, Y, Z) class ids -> (H, W, 3) uint8 RGB: the top-most non-free class per column, x up, y left."""
    t = get_table(table)
    colors = np.array(t.colors, np.uint8)
    occ = semantics != t.free_class
    if mask is not None:
        occ &= mask.astype(bool)
    top = np.where(occ.any(2), semantics.shape[2] - 1 - np.argmax(occ[:, :, ::-1], axis=2), -1)
    cls = np.take_along_axis(semantics, np.clip(top, 0, None)[..., None], 2)[..., 0]
    img = colors[cls]
    img[top < 0] = (40, 40, 40)
    return img[::-1, ::-1]      # rows: x forward at the top; columns: y left at the left


def frame_picture(scene_record, index: int = 0, cell: int = 3) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the frame's camera images in a grid, then BEVs of semantics,
    semantics within mask_camera, and mask_lidar / mask_camera coverage."""
    import cv2

    f = scene_record.frames[index]
    ims = [np.ascontiguousarray(im) for im in f.images]
    h, w = ims[0].shape[:2]
    for im, cam in zip(ims, scene_record.cameras):
        cv2.putText(im, cam.name, (2, 10), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (255, 255, 255), 1)
    cols = 3
    rows = [np.concatenate(ims[i:i + cols] + [np.zeros_like(ims[0])] * (cols - len(ims[i:i + cols])), 1)
            for i in range(0, len(ims), cols)]
    cams = np.concatenate(rows, 0)
    b1 = bev(f.semantics, scene_record.class_table)
    b2 = bev(f.semantics, scene_record.class_table, f.mask_camera)
    cov = np.stack([f.mask_lidar.any(2) * 255, f.mask_camera.any(2) * 255, np.zeros(f.mask_lidar.shape[:2])], -1)
    cov = cov[::-1, ::-1].astype(np.uint8)
    bevs = np.concatenate([b1, b2, cov], 1)
    bevs = np.repeat(np.repeat(bevs, cell, 0), cell, 1)
    width = max(cams.shape[1], bevs.shape[1])
    pad = lambda a: np.pad(a, ((0, 0), (0, width - a.shape[1]), (0, 0)))  # noqa: E731
    return np.concatenate([pad(cams), pad(bevs)], 0)


def save_frame_picture(scene_record, path: str, index: int = 0, cell: int = 3) -> str:
    import cv2

    img = frame_picture(scene_record, index, cell)
    if not cv2.imwrite(str(path), img[..., ::-1]):
        raise OSError(f"save_frame_picture: could not write {path}")
    return str(path)


def main(argv=None):
    from .generate import generate_scene
    from .presets import get_preset

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="test")
    ap.add_argument("--dataset", default="nuscenes", choices=["nuscenes", "waymo"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scene", type=int, default=0)
    ap.add_argument("--frames", type=int, default=None, help="generate only this many keyframes")
    ap.add_argument("--index", type=int, default=0)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    over = {"frames": a.frames} if a.frames else {}
    rec = generate_scene(get_preset(a.preset, dataset=a.dataset, **over), a.scene, a.seed, progress=True)
    print(save_frame_picture(rec, a.out, a.index))


if __name__ == "__main__":
    main()
