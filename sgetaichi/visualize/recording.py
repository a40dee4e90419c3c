"""A rerun recording (``.rrd`` file) of one scene's run, on a ``frame`` timeline (rerun-sdk).

Written to a file only (a file sink; no viewer is started); open it with ``rerun FILE.rrd``.
Entities (``frame`` = the scene's frame index; the common frame ``world`` is the first
frame's ego frame, z up):

=====================================  =================================================
``world/ego``                          Transform3D: this frame's ego pose in ``world``
``world/ego/cameras/<name>``           Transform3D (cam_to_ego), Pinhole, the camera image
``world/ego/occupancy/gt``             Points3D: occupied GT voxel centres, class colours
``world/ego/occupancy/pred``           Points3D: predicted occupied voxel centres
``world/ego/gaussians``                Points3D: the fine Gaussians' centres, PCA colour,
                                       alpha = opacity, radius = mean scale
``world/ego/instances/pred``           Boxes3D: tracked instances, labelled with their ids
``world/ego/instances/gt``             Boxes3D: the GT instances, labelled with their ids
``world/ego_path``                     LineStrips3D: the ego path up to this frame
=====================================  =================================================

Class colours come from the dataset's class table (also logged as an AnnotationContext,
so hovering a voxel names its class). :func:`recording_frames` reads a file back.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .hidden import voxel_centres

TIMELINE = "frame"


def _import_rerun():
    try:
        import rerun as rr
    except ImportError as e:   # the optional "viz" extra
        raise ImportError(f"--rerun needs rerun-sdk (pip install 'sgetaichi[viz]'): {e}") from None
    return rr


def _voxel_points(sem: np.ndarray, free_class: int, origin, voxel_size, keep=None):
    occ = sem != free_class
    if keep is not None:
        occ &= keep
    idx = np.argwhere(occ)
    return voxel_centres(idx, origin, voxel_size).astype(np.float32), sem[occ].astype(np.int64)


def _boxes(inst: np.ndarray, sem: np.ndarray, origin, voxel_size, table):
    """Axis-aligned boxes of each instance id's voxels: centres, half sizes, labels, class ids."""
    ids = np.unique(inst[inst > 0])
    centres, halves, labels, classes = [], [], [], []
    vs = np.broadcast_to(np.asarray(voxel_size, np.float64), (3,))
    for i in ids.tolist():
        idx = np.argwhere(inst == i)
        lo = voxel_centres(idx.min(0, keepdims=True), origin, vs)[0] - vs / 2
        hi = voxel_centres(idx.max(0, keepdims=True), origin, vs)[0] + vs / 2
        cls = int(np.bincount(sem[inst == i].ravel()).argmax())
        centres.append((lo + hi) / 2)
        halves.append((hi - lo) / 2)
        labels.append(f"{table.classes[cls].name} #{i}")
        classes.append(cls)
    return np.asarray(centres, np.float32).reshape(-1, 3), np.asarray(halves, np.float32).reshape(-1, 3), labels, \
        classes


def write_recording(path, records, table, grid_range, voxel_size, pca=None, application_id: str = "sgetaichi",
                    jpeg_quality: int = 80, observed_only: bool = False) -> str:
    """Write ``records`` (:func:`~.scene_run.run_scene`, images kept) to ``path`` (.rrd); returns the path.

    Args:
        pca: a fitted :class:`~.pca.FeaturePCA` for the Gaussians' colours (None: fit on all frames).
        observed_only: log only the voxels inside mask_camera (smaller files).
    """
    rr = _import_rerun()
    from sgetaichi.data.visualize import instance_color

    from .pca import FeaturePCA

    if not records:
        raise ValueError("write_recording: no frames")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    origin = [float(v) for v in grid_range[:3]]
    if pca is None:
        pca = FeaturePCA().fit([r.gaussians.feats for r in records])
    colors = np.asarray(table.colors, np.uint8)
    rec = rr.RecordingStream(application_id, recording_id=f"{records[0].scene}")
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world", rr.AnnotationContext([rr.ClassDescription(info=rr.AnnotationInfo(id=c.id, label=c.name,
                                                                                       color=c.color))
                                           for c in table.classes]), static=True)
    to_world = np.linalg.inv(records[0].ego_to_global)
    path_pts = []
    for r in records:
        rec.set_time(TIMELINE, sequence=int(r.frame_index))
        pose = to_world @ r.ego_to_global
        path_pts.append(pose[:3, 3])
        rec.log("world/ego", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        rec.log("world/ego_path", rr.LineStrips3D([np.asarray(path_pts, np.float32)], colors=[(20, 20, 20)],
                                                  radii=0.1))
        if r.images is not None:
            names = r.cam_names or [f"cam{i}" for i in range(len(r.images))]
            for name, img, k, c2e in zip(names, r.images, r.intrinsics, r.cam_to_ego):
                ent = f"world/ego/cameras/{name}"
                h, w = img.shape[:2]
                rec.log(ent, rr.Transform3D(translation=c2e[:3, 3], mat3x3=c2e[:3, :3]))
                rec.log(ent, rr.Pinhole(image_from_camera=k, width=w, height=h, camera_xyz=rr.ViewCoordinates.RDF,
                                        image_plane_distance=1.0))
                image = rr.Image(np.ascontiguousarray(img))
                rec.log(ent, image.compress(jpeg_quality=jpeg_quality) if jpeg_quality else image)
        keep = r.mask_camera if observed_only else None
        for name, sem in (("gt", r.semantics), ("pred", r.pred_semantics)):
            pts, cls = _voxel_points(sem, table.free_class, origin, voxel_size, keep)
            rec.log(f"world/ego/occupancy/{name}", rr.Points3D(pts, colors=colors[cls], class_ids=cls,
                                                                radii=0.5 * float(voxel_size)))
        g = r.gaussians
        rgba = np.concatenate([pca.colors(g.feats), np.clip(g.opacities, 0, 1)[:, None]], 1)
        rec.log("world/ego/gaussians", rr.Points3D(g.means, colors=(rgba * 255).round().astype(np.uint8),
                                                   radii=np.clip(g.scales.mean(axis=1), 0.05, 2.0)))
        for name, inst, sem in (("pred", r.pred_instances, r.pred_semantics), ("gt", r.instances, r.semantics)):
            c, h, labels, cls = _boxes(inst, sem, origin, voxel_size, table)
            ids = np.asarray([int(s.rsplit("#", 1)[1]) for s in labels], np.int64)
            rec.log(f"world/ego/instances/{name}", rr.Boxes3D(centers=c, half_sizes=h, labels=labels,
                                                              colors=instance_color(ids), class_ids=cls))
    rec.flush()
    rec.disconnect()
    return str(path)


def recording_frames(path) -> dict:
    """{entity path: sorted frame-timeline values it was logged at} of an .rrd file (static data: [])."""
    _import_rerun()
    from rerun.chunk import RrdReader

    out: dict = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        ent = str(chunk.entity_path)
        frames = out.setdefault(ent, set())
        if TIMELINE in chunk.timeline_names:
            frames.update(int(v) for v in chunk.to_record_batch().column(TIMELINE).to_pylist() if v is not None)
    return {k: sorted(v) for k, v in out.items()}


__all__ = ["write_recording", "recording_frames", "TIMELINE"]
