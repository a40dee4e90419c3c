"""Pictures of a dataset item: camera images with LiDAR depth overlaid, BEVs of semantics and instances.

All functions take numpy arrays and return (H, W, 3) uint8 RGB images. BEVs
look down on the ego grid with ego +x (forward) up and +y (left) to the left.
"""
from __future__ import annotations

import cv2
import numpy as np


def depth_overlay(image: np.ndarray, depth: np.ndarray, max_depth: float = 40.0, radius: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 RGB + (H, W) depth (0 = none) -> image with the LiDAR returns coloured by depth
    (turbo colour map: near red, far blue), one pixel per return (or discs of ``radius``)."""
    out = image.copy()
    v, u = np.nonzero(depth > 0)
    if len(u) == 0:
        return out
    d = np.clip(depth[v, u] / max_depth, 0, 1)
    cols = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
    if radius <= 0:
        out[v, u] = cols
        return out
    for x, y, c in zip(u, v, cols):
        cv2.circle(out, (int(x), int(y)), radius, tuple(int(a) for a in c), -1)
    return out


def _top_down(values: np.ndarray, keep: np.ndarray):
    """Per (x, y) column the value at the highest z where ``keep`` holds; (X, Y) values and (X, Y) has-any."""
    z = keep.shape[2] - 1 - np.argmax(keep[:, :, ::-1], axis=2)
    top = np.take_along_axis(values, z[..., None], axis=2)[..., 0]
    return top, keep.any(axis=2)


def _orient(bev: np.ndarray) -> np.ndarray:
    # rows = x descending (forward up), columns = y descending (left on the left)
    return bev[::-1, ::-1]


def bev_semantics(semantics: np.ndarray, colors, free_class: int, mask: np.ndarray | None = None) -> np.ndarray:
    """(X, Y, Z) class ids -> (X, Y, 3) BEV: colour of the highest occupied voxel; free columns light
    grey; columns with no observed voxel (``mask``, e.g. mask_camera) dark grey."""
    lut = np.asarray(colors, np.uint8)
    occ = semantics != free_class
    top, any_occ = _top_down(semantics, occ)
    img = np.where(any_occ[..., None], lut[top], np.uint8(235))
    if mask is not None:
        img[~mask.any(axis=2)] = 60
    return _orient(img.astype(np.uint8))


def instance_color(ids: np.ndarray) -> np.ndarray:
    """(...) instance ids -> (..., 3) uint8 distinct saturated colours (golden-ratio hues)."""
    if ids.size == 0:  # cv2 rejects empty images
        return np.zeros(ids.shape + (3,), np.uint8)
    h = ((ids.astype(np.float64) * 0.618033988749895) % 1.0 * 179).astype(np.uint8)
    hsv = np.stack([h, np.full_like(h, 220), np.full_like(h, 255)], -1)
    return cv2.cvtColor(hsv.reshape(-1, 1, 3), cv2.COLOR_HSV2RGB).reshape(ids.shape + (3,))


def bev_instances(instances: np.ndarray, semantics: np.ndarray, free_class: int) -> np.ndarray:
    """(X, Y, Z) instance ids -> (X, Y, 3) BEV: each instance's colour; other occupied columns grey."""
    inst = instances > 0
    top, any_inst = _top_down(instances, inst)
    occ = (semantics != free_class).any(axis=2)
    img = np.full(top.shape + (3,), 235, np.uint8)
    img[occ] = 150
    img[any_inst] = instance_color(top[any_inst])
    return _orient(img)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.putText(out, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _ego_marker(bev: np.ndarray) -> np.ndarray:
    h, w = bev.shape[:2]
    out = bev.copy()
    pts = np.array([[w // 2, h // 2 - 6], [w // 2 - 4, h // 2 + 4], [w // 2 + 4, h // 2 + 4]], np.int32)
    cv2.fillPoly(out, [pts], (0, 0, 0))
    return out


def sample_picture(item: dict, table, title: str = "", bev_px: int | None = None) -> np.ndarray:
    """A dataset frame item -> one picture: the cameras (with LiDAR depth) in rows of three, then the
    BEVs of semantics (grey outside mask_camera) and instances."""
    imgs = (item["images"].permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
    depth = item["lidar_depth"].numpy()
    names = item.get("cam_names") or [f"cam {i}" for i in range(len(imgs))]
    tiles = [_label(depth_overlay(im, d), n) for im, d, n in zip(imgs, depth, names)]
    h, w = tiles[0].shape[:2]
    cols = 3
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[r:r + cols], 1) for r in range(0, len(tiles), cols)]
    cams = np.concatenate(rows, 0)
    sem, inst = item["semantics"].numpy(), item["instances"].numpy()
    size = bev_px or cams.shape[0]
    b1 = bev_semantics(sem, table.colors, table.free_class, item["mask_camera"].numpy())
    b2 = bev_instances(inst, sem, table.free_class)
    b1, b2 = (cv2.resize(b, (size, size), interpolation=cv2.INTER_NEAREST) for b in (b1, b2))
    b1 = _label(_ego_marker(b1), "semantics (dark: unobserved)")
    b2 = _label(_ego_marker(b2), f"instances ({len(np.unique(inst)) - 1})")
    bevs = np.concatenate([b1, b2], 1)
    if bevs.shape[0] != cams.shape[0]:
        pad = np.zeros((cams.shape[0] - bevs.shape[0], bevs.shape[1], 3), np.uint8) if bevs.shape[0] < cams.shape[0] else None
        bevs = np.concatenate([bevs, pad], 0) if pad is not None else cv2.resize(bevs, (bevs.shape[1] * cams.shape[0] // bevs.shape[0], cams.shape[0]))
    pic = np.concatenate([cams, bevs], 1)
    if title:
        bar = np.full((18, pic.shape[1], 3), 30, np.uint8)
        pic = np.concatenate([_label(bar, title), pic], 0)
    return pic


def class_legend(table, width: int) -> np.ndarray:
    """A strip naming each non-free class in its colour."""
    cells = []
    for c in table.classes:
        if c.id == table.free_class:
            continue
        cell = np.full((16, 130, 3), 255, np.uint8)
        cell[3:13, 3:17] = c.color
        cv2.putText(cell, c.name[:18], (20, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        cells.append(cell)
    per_row = max(1, width // 130)
    rows = []
    for r in range(0, len(cells), per_row):
        row = np.concatenate(cells[r:r + per_row], 1)
        rows.append(np.pad(row, ((0, 0), (0, width - row.shape[1]), (0, 0)), constant_values=255))
    return np.concatenate(rows, 0)


def comparison_picture(item: dict, pred_sem, pred_inst, table, title: str = "", bev_px: int = 240) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the front camera over GT | predicted semantics | GT | predicted instances.

    ``item`` is a dataset item (``semantics``, ``instances``, ``mask_camera``,
    ``images``); ``pred_sem`` / ``pred_inst`` are (X, Y, Z) class and instance ids.
    Bird's-eye views as :func:`sample_picture`; instance colours follow the ids.
    """
    sem, inst = item["semantics"].numpy(), item["instances"].numpy()
    mask = item["mask_camera"].numpy()
    views = [
        ("GT semantics", bev_semantics(sem, table.colors, table.free_class, mask)),
        ("predicted semantics", bev_semantics(pred_sem, table.colors, table.free_class, mask)),
        (f"GT instances ({len(np.unique(inst)) - 1})", bev_instances(inst, sem, table.free_class)),
        (f"predicted instances ({len(np.unique(pred_inst)) - 1})",
         bev_instances(pred_inst, pred_sem, table.free_class)),
    ]
    tiles = [_label(_ego_marker(cv2.resize(v, (bev_px, bev_px), interpolation=cv2.INTER_NEAREST)), name)
             for name, v in views]
    row = np.concatenate(tiles, 1)
    cam = (item["images"][0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    cam = cv2.resize(cam, (row.shape[1], round(cam.shape[0] * row.shape[1] / cam.shape[1])))
    pic = np.concatenate([_label(cam, "front camera"), row], 0)
    if title:
        bar = np.full((18, pic.shape[1], 3), 30, np.uint8)
        pic = np.concatenate([_label(bar, title), pic], 0)
    return pic


def dataset_sample_picture(ds, index: int, name: str = "", legend: bool = True) -> np.ndarray:
    """(H, W, 3) uint8 RGB of frame ``index`` of a dataset of :func:`sgetaichi.data.build_dataset`.

    Cameras with LiDAR depth and BEVs of the GT (:func:`sample_picture`), titled with
    ``name``, the scene, frame and token, and the class legend below.
    """
    from .errors import DatasetError

    if not 0 <= index < len(ds):
        raise DatasetError(f"index {index} is outside the {len(ds)} frames of the split")
    item = ds[index]
    item["cam_names"] = ds.frames[index].cam_names
    title = f"{name}[{index}]  {item['scene']} frame {item['frame_index']}  token {item['sample_token'][:8]}"
    pic = sample_picture(item, ds.table, title)
    if legend:
        pic = np.concatenate([pic, class_legend(ds.table, pic.shape[1])], 0)
    return pic


def write_png(path: str, rgb: np.ndarray) -> str:
    """Write an RGB uint8 picture as PNG (folders created); an OSError naming the file if it cannot."""
    import os

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if not cv2.imwrite(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(0, "could not write the picture", path)
    return path
