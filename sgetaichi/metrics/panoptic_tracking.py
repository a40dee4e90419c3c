"""Streaming metrics for 4D panoptic occupancy tracking: STQ, AQ, STQ_1, AQ_1, mIoU, IoU.

Frames arrive in scene order, each with a scene id. Per frame the inputs are
predicted semantics and instance ids, ground-truth semantics and instance ids
(0 = no instance) and an optional valid mask, all of one grid shape (X, Y, Z).
Only voxels that are valid *and* whose ground truth is not ``ignore_index`` are
counted at all, for every term below and in both protocols. Class and id
ranges are checked on those counted voxels (values elsewhere are never read).

Segmentation quality (identical in both protocols)
---------------------------------------------------
One confusion matrix ``[gt, pred]`` over all frames of all scenes. Free space
is an ordinary class of the matrix, so predicting a class on a gt-free voxel
is a false positive of that class. ``IoU_c = TP / (TP + FP + FN)``.

- ``mIoU`` (= ``SQ``): mean of IoU_c over the non-free classes that have at
  least one ground-truth voxel (classes seen only in predictions are left out).
- ``mIoU_things`` / ``mIoU_stuff``: the same mean restricted to the thing
  classes / to the non-thing, non-free classes. A mean over no class is 0.
- ``IoU``: binary occupancy IoU, occupied (any non-free class) against free,
  read from the same matrix.

Association quality (after STEP, Weber et al. 2021)
---------------------------------------------------
For ground-truth tracks g and predicted tracks p of one scene, with
``TPA(p, g)`` the number of voxels they share over the scene and
``IoU(p, g) = TPA / (|p| + |g| - TPA)`` their track-level IoU::

    AQ = 1 / (number of gt tracks over all scenes)
         * sum_g 1/|g| * sum_p TPA(p, g) * IoU(p, g)

Tracks of different scenes never match (each scene is scored on its own and
the sums are pooled). AQ is 0 where there are no gt tracks.
``STQ = sqrt(SQ * AQ)``. ``AQ_1`` / ``STQ_1`` are the same with every frame
treated as a scene of its own: identity switches between frames cost nothing,
so they measure single-frame panoptic quality.

What counts as a track is the protocol:

``protocol="lags"`` (default; LaGS's public evaluation, used by the paper's tables)
    - gt track: one gt instance id (!= 0) within a scene, over voxels whose gt
      class is a thing class. Keyed by the id alone.
    - predicted track: one predicted instance id (!= 0) within a scene,
      whatever class was predicted at those voxels. Keyed by the id alone.
    - thing voxels whose gt instance id is 0 (no instance known) are left out
      of AQ for gt and prediction alike.

``protocol="step"`` (the STEP paper's / deeplab2's choices)
    - tracks are keyed by (class, id): the same id under two classes is two
      tracks, for gt and for prediction.
    - predicted tracks live only on voxels *predicted* as a thing class, and
      predicted id 0 is a track of its own per class (a thing prediction with
      no id still takes part, as one big track of that class).
    - thing voxels with gt id 0 are "crowd": removed from gt and prediction.

Differences in practice: a prediction that puts an instance id on a voxel
predicted as a stuff class counts under "lags" but not under "step"; a thing
prediction without an id is ignored by "lags" but forms a (usually poor) track
under "step"; one predicted id used under two thing classes is one track under
"lags" and two under "step" (likewise for gt). Thing voxels with gt id 0 are
removed in both protocols. One deliberate departure from deeplab2's own code: it
counts predicted thing voxels that fall on ignore-labelled gt in the predicted
tracks' sizes; here ignore voxels are removed for both protocols, as above.
And deeplab2's segmentation term averages IoU over every class with a
non-empty union (free space included); here SQ is the paper's mIoU in both
protocols, so "step" changes only AQ (and with it STQ, AQ_1, STQ_1).

Hidden voxels (optional, ``hidden=True``; off by default, so neither protocol's figures move)
--------------------------------------------------------------------------------------------
Voxels outside this frame's camera mask that contain the centre of a voxel that was in
the camera mask of an earlier frame of the scene, moved into this frame by the ego poses
(:mod:`.hidden` has the exact rule). They are scored whatever the ``valid`` mask says
(only gt ``ignore_index`` voxels are left out), in one confusion matrix over all frames
with free as a class: ``mIoU_hidden`` (mean IoU over the non-free classes with ground
truth there, 0 when none), ``IoU_hidden`` (occupied against free), ``num_hidden_voxels``,
and ``mIoU_hidden_by_age``: the same split by how many frames ago the voxel was last
visible (1-2, 3-5, 6+), each bin with its mIoU, IoU and voxel count. Each frame then
also needs ``camera_mask``, ``ego_to_global`` and the grid (origin, voxel size). Only
meaningful where labels are complete behind occluders (the synthetic world).

Memory: the state holds the global confusion matrix, the pooled AQ sums of
finished scenes, and the track tables of the one open scene; a scene's AQ is
folded into the sums when the next scene starts (or provisionally in
:meth:`PanopticTrackingMetrics.compute`). The set of finished scene ids is kept
so that a scene id that comes back after another scene started is an error.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .hidden import AGE_BINS, SceneVisibility, age_bin, check_pose, hidden_scores, parse_grid

PROTOCOLS = ("lags", "step")
MAX_INSTANCE_ID = 2**32 - 1          # ids must fit 32 bits: keys are (class << 32) | id
_NO_TRACK = -1                       # sentinel key of "no track at this voxel"


def _to_numpy(x, name: str) -> np.ndarray:
    """A numpy view of a numpy array or torch tensor (copied to the host if needed)."""
    if isinstance(x, np.ndarray):
        return x
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a hard dependency of the project
        torch = None
    if torch is not None and isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    raise TypeError(f"{name}: expected a numpy array or torch tensor, got {type(x).__name__}")


def _int_array(x, name: str) -> np.ndarray:
    a = _to_numpy(x, name)
    if a.dtype == np.bool_ or not np.issubdtype(a.dtype, np.integer):
        raise TypeError(f"{name}: expected an integer array, got dtype {a.dtype}")
    return a


@dataclass
class _SceneTracks:
    """Track tables of one open scene: voxel counts per gt track, per predicted track, per pair."""

    scene_id: object
    frames: int = 0
    gt: dict = field(default_factory=dict)      # gt key -> |g|
    pred: dict = field(default_factory=dict)    # pred key -> |p|
    pairs: dict = field(default_factory=dict)   # (gt key, pred key) -> TPA
    gt_class: dict = field(default_factory=dict)  # (gt key, gt class id) -> voxels
    confusion: np.ndarray | None = None         # (C, C) int64, this scene only
    aq1_sum: float = 0.0                        # sum over frames of the per-frame AQ numerators
    n_gt_1: int = 0                             # gt tracks counted frame by frame
    visibility: SceneVisibility | None = None   # earlier frames' camera masks (hidden voxels only)

    def track_aq(self) -> dict:
        """gt key -> 1/|g| sum_p TPA^2 / (|p| + |g| - TPA), for every gt track of the scene."""
        out = dict.fromkeys(self.gt, 0.0)
        for (g, p), tpa in self.pairs.items():
            gs = self.gt[g]
            out[g] += tpa * tpa / (gs * (gs + self.pred[p] - tpa))
        return out

    def aq_sum(self) -> float:
        """sum_g 1/|g| sum_p TPA^2 / (|p| + |g| - TPA) over this scene's tracks."""
        return sum(self.track_aq().values())

    def track_classes(self) -> dict:
        """gt key -> its class: the gt class of most of its voxels (ties: the lower id)."""
        best: dict = {}
        for (g, c), n in self.gt_class.items():
            if g not in best or (-n, c) < best[g]:
                best[g] = (-n, c)
        return {g: c for g, (_, c) in best.items()}


def _add_counts(table: dict, keys, counts) -> None:
    for k, c in zip(keys, counts):
        table[k] = table.get(k, 0) + c


class PanopticTrackingMetrics:
    """Accumulates STQ / AQ / STQ_1 / AQ_1 / mIoU / IoU over a stream of frames.

    Args:
        num_classes: number of semantic classes C, free included; ids 0..C-1.
        thing_classes: ids of the classes that carry instance ids.
        free_class: id of free space.
        ignore_index: gt label of voxels left out of everything (may be >= C).
        protocol: "lags" (default) or "step"; see the module docstring.
        class_names: optional names (length C) for the results and tables.
        per_scene: also keep a small per-scene summary (AQ, AQ_1, mIoU, STQ,
            track count, frames), returned by ``compute()["per_scene"]``, for
            finding the scenes where tracking fails. O(C^2) ints per scene.
        hidden: also score the hidden voxels (see the module docstring); every
            ``update`` then needs ``camera_mask`` and ``ego_to_global``.
        grid: the grid's origin and voxel size for ``hidden``: a dict with
            ``range`` (6 numbers, metres) and ``voxel_size`` (as the data readers'
            ``grid``) or ``(origin (3,), voxel_size)``; ``update(grid=...)`` may
            give it per frame instead.
    """

    def __init__(self, num_classes: int, thing_classes, free_class: int, ignore_index: int = 255,
                 protocol: str = "lags", class_names=None, per_scene: bool = False, hidden: bool = False,
                 grid=None):
        if int(num_classes) < 2:
            raise ValueError(f"num_classes must be >= 2, got {num_classes}")
        self.num_classes = C = int(num_classes)
        if not 0 <= int(free_class) < C:
            raise ValueError(f"free_class {free_class} is not a class id in 0..{C - 1}")
        self.free_class = int(free_class)
        self.thing_classes = sorted({int(c) for c in thing_classes})
        bad = [c for c in self.thing_classes if not 0 <= c < C or c == self.free_class]
        if bad:
            raise ValueError(f"thing_classes {bad} are not non-free class ids in 0..{C - 1}")
        if 0 <= int(ignore_index) < C:
            raise ValueError(f"ignore_index {ignore_index} collides with a class id in 0..{C - 1}")
        self.ignore_index = int(ignore_index)
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
        self.protocol = protocol
        if class_names is not None and len(class_names) != C:
            raise ValueError(f"class_names has {len(class_names)} names for {C} classes")
        self.class_names = list(class_names) if class_names is not None else [str(i) for i in range(C)]
        self.keep_per_scene = bool(per_scene)
        self.hidden = bool(hidden)
        self.grid = parse_grid(grid) if grid is not None else None
        # class id -> is a thing class (ids are range-checked before the lookup)
        self._is_thing = np.zeros(C, dtype=bool)
        self._is_thing[self.thing_classes] = True
        self._stuff = [c for c in range(C) if c not in self.thing_classes and c != self.free_class]
        self.reset()

    def reset(self) -> None:
        """Forget everything accumulated."""
        C = self.num_classes
        self._confusion = np.zeros((C, C), dtype=np.int64)   # finished scenes
        self._aq_sum = 0.0          # pooled AQ numerators of finished scenes
        self._n_gt = 0              # gt tracks of finished scenes
        self._aq1_sum = 0.0
        self._n_gt_1 = 0
        self._frames = 0
        self._finished: set = set()
        self._scene: _SceneTracks | None = None
        self._scene_summaries: list[dict] = []
        self._class_aq_sum = np.zeros(C, dtype=np.float64)   # per gt class, finished scenes
        self._class_n_gt = np.zeros(C, dtype=np.int64)
        self._hidden_confusion = np.zeros((len(AGE_BINS), C, C), dtype=np.int64)  # per age bin, every frame

    # ------------------------------------------------------------------ input
    def _check(self, pred_semantics, pred_instances, gt_semantics, gt_instances, valid):
        arrays = {
            "pred_semantics": _int_array(pred_semantics, "pred_semantics"),
            "pred_instances": _int_array(pred_instances, "pred_instances"),
            "gt_semantics": _int_array(gt_semantics, "gt_semantics"),
            "gt_instances": _int_array(gt_instances, "gt_instances"),
        }
        if valid is not None:
            v = _to_numpy(valid, "valid")
            if v.dtype != np.bool_:
                if not np.issubdtype(v.dtype, np.integer):
                    raise TypeError(f"valid: expected a bool or 0/1 integer mask, got dtype {v.dtype}")
                v = v != 0
            arrays["valid"] = v
        shape = arrays["gt_semantics"].shape
        for name, a in arrays.items():
            if a.shape != shape:
                raise ValueError(f"{name} has shape {tuple(a.shape)}, gt_semantics has {tuple(shape)}")
        ps, gs = arrays["pred_semantics"], arrays["gt_semantics"]
        return ps, arrays["pred_instances"], gs, arrays["gt_instances"], arrays.get("valid")

    def _check_values(self, g, p, gid, pid) -> None:
        """Range checks on the counted voxels (values elsewhere are never read)."""
        if g.size == 0:
            return
        C = self.num_classes
        for name, a in (("gt_semantics", g), ("pred_semantics", p)):
            lo, hi = int(a.min()), int(a.max())
            if lo < 0 or hi >= C:
                bad = np.unique(a[(a < 0) | (a >= C)])[:5].tolist()
                extra = f" and ignore_index {self.ignore_index}" if name == "gt_semantics" else ""
                raise ValueError(f"{name} has ids {bad} outside the classes 0..{C - 1}{extra}")
        for name, a in (("pred_instances", pid), ("gt_instances", gid)):
            if np.issubdtype(a.dtype, np.signedinteger) and int(a.min()) < 0:
                raise ValueError(f"{name} has negative ids (min {int(a.min())}); 0 means no instance")
            if int(a.max()) > MAX_INSTANCE_ID:
                raise ValueError(f"{name} has ids up to {int(a.max())}, above {MAX_INSTANCE_ID}")

    # ----------------------------------------------------------------- update
    def update(self, scene_id, pred_semantics, pred_instances, gt_semantics, gt_instances,
               valid=None, camera_mask=None, ego_to_global=None, grid=None) -> None:
        """Add one frame.

        Args:
            scene_id: hashable id of the frame's scene. Frames of a scene must be
                consecutive: a scene id seen before another scene started is an error.
            pred_semantics: (X, Y, Z) int class ids in 0..C-1.
            pred_instances: (X, Y, Z) int >= 0, 0 = no instance.
            gt_semantics: (X, Y, Z) int class ids in 0..C-1 or ``ignore_index``.
            gt_instances: (X, Y, Z) int >= 0, 0 = no instance.
            valid: optional (X, Y, Z) bool / 0-1 mask of the voxels to score.
            camera_mask: (X, Y, Z) bool / 0-1, the frame's camera visibility mask
                (``hidden=True`` only; needed whatever ``valid`` is).
            ego_to_global: (4, 4) float ego -> global pose of the frame (``hidden=True`` only).
            grid: this frame's grid (see the constructor) if not given there.
        Numpy arrays or torch tensors (any device).
        """
        ps, pi, gs, gi, valid = self._check(pred_semantics, pred_instances, gt_semantics,
                                            gt_instances, valid)
        if self.hidden:  # checked before anything is counted, so a bad frame changes nothing
            hidden_inputs = self._check_hidden(scene_id, gs.shape, camera_mask, ego_to_global, grid)
        C = self.num_classes
        gs, ps = gs.reshape(-1), ps.reshape(-1)
        keep = gs != self.ignore_index
        if valid is not None:
            keep &= valid.reshape(-1)
        idx = np.flatnonzero(keep)
        g = gs[idx]
        p = ps[idx]
        gid = gi.reshape(-1)[idx]
        pid = pi.reshape(-1)[idx]
        self._check_values(g, p, gid, pid)
        if self.hidden:
            hidden_inputs = self._hidden_voxels(scene_id, gs, ps, *hidden_inputs)
        scene = self._open_scene(scene_id)
        if self.hidden:
            self._add_hidden(scene, *hidden_inputs)

        code = g.astype(np.intp) * C
        code += p
        scene.confusion += np.bincount(code, minlength=C * C).reshape(C, C)

        # Tracks: everything below runs on the counted voxels only.
        g_thing = self._is_thing[g]
        has_gid = gid != 0
        gt_mask = g_thing & has_gid
        crowd = g_thing & ~has_gid
        pred_mask = (pid != 0) if self.protocol == "lags" else self._is_thing[p]
        pred_mask &= ~crowd
        sel = np.flatnonzero(gt_mask | pred_mask)
        scene.frames += 1
        self._frames += 1
        if sel.size == 0:
            return
        gkey = gid[sel].astype(np.int64)
        pkey = pid[sel].astype(np.int64)
        if self.protocol == "step":           # keys (class << 32) | id
            gkey |= g[sel].astype(np.int64) << 32
            pkey |= p[sel].astype(np.int64) << 32
        gkey[~gt_mask[sel]] = _NO_TRACK
        pkey[~pred_mask[sel]] = _NO_TRACK
        # Compact each side to small local indices, then one bincount gives the
        # (gt x pred) overlap table of this frame. The sentinel (sorted first)
        # row / column holds voxels that are in a track on one side only.
        gu, ginv = np.unique(gkey, return_inverse=True)
        pu, pinv = np.unique(pkey, return_inverse=True)
        table = np.bincount(ginv * pu.size + pinv, minlength=gu.size * pu.size).reshape(gu.size, pu.size)
        g0 = int(gu[0] == _NO_TRACK)
        p0 = int(pu[0] == _NO_TRACK)
        gsize = table.sum(axis=1)[g0:]
        psize = table.sum(axis=0)[p0:]
        tpa = table[g0:, p0:]
        scene.n_gt_1 += gsize.size
        if tpa.size:
            # Per-frame AQ (AQ_1): this frame is its own scene.
            t = tpa.astype(np.float64)
            union = gsize[:, None] + psize[None, :] - tpa
            scene.aq1_sum += float(((t * t / np.maximum(union, 1)).sum(axis=1) / gsize).sum())

        gkeys = gu[g0:].tolist()
        pkeys = pu[p0:].tolist()
        _add_counts(scene.gt, gkeys, gsize.tolist())
        # The gt classes under each gt track (for per-class AQ): one bincount over (track, class).
        in_gt = gt_mask[sel]
        cls_counts = np.bincount(ginv[in_gt] * C + g[sel][in_gt], minlength=gu.size * C).reshape(gu.size, C)[g0:]
        rows, cols = np.nonzero(cls_counts)
        _add_counts(scene.gt_class, [(gkeys[r], c) for r, c in zip(rows.tolist(), cols.tolist())],
                    cls_counts[rows, cols].tolist())
        _add_counts(scene.pred, pkeys, psize.tolist())
        rows, cols = np.nonzero(tpa)
        _add_counts(scene.pairs, [(gkeys[r], pkeys[c]) for r, c in zip(rows.tolist(), cols.tolist())],
                    tpa[rows, cols].tolist())

    # ------------------------------------------------------------ hidden voxels
    def _check_hidden(self, scene_id, shape, camera_mask, ego_to_global, grid):
        """The hidden-voxel inputs of one frame, checked: (camera mask bool (X, Y, Z), pose (4, 4),
        origin (3,), voxel size)."""
        frame = self._scene.frames if self._scene is not None and self._scene.scene_id == scene_id else 0
        where = f"hidden voxels, scene {scene_id!r} frame {frame}"
        if camera_mask is None:
            raise ValueError(f"{where}: camera_mask is missing; hidden-voxel scoring needs every frame's camera mask")
        cam = _to_numpy(camera_mask, "camera_mask")
        if cam.dtype != np.bool_:
            if not np.issubdtype(cam.dtype, np.integer):
                raise TypeError(f"{where}: camera_mask must be a bool or 0/1 integer mask, got dtype {cam.dtype}")
            cam = cam != 0
        if cam.shape != shape:
            raise ValueError(f"{where}: camera_mask has shape {tuple(cam.shape)}, gt_semantics has {tuple(shape)}")
        pose = check_pose(ego_to_global, where)
        if grid is None and self.grid is None:
            raise ValueError(f"{where}: no grid; pass grid= (origin and voxel size) to the metrics or to update")
        origin, size = parse_grid(grid, f"{where}: grid") if grid is not None else self.grid
        return cam, pose, origin, size

    def _hidden_voxels(self, scene_id, gs, ps, cam, pose, origin, size):
        """This frame's hidden voxels (flat indices), their age bins, and what ``_add_hidden`` records.

        ``gs``, ``ps``: the frame's flat gt and predicted classes (every voxel)."""
        scene = self._scene if self._scene is not None and self._scene.scene_id == scene_id else None
        t = scene.frames if scene is not None else 0
        if scene is not None and scene.visibility is not None and scene.visibility.frames:
            last = scene.visibility.last_seen(pose, origin, size, cam.shape).reshape(-1)
            idx = np.flatnonzero((last >= 0) & ~cam.reshape(-1) & (gs != self.ignore_index))
        else:
            last, idx = None, np.zeros(0, dtype=np.intp)
        g, p = gs[idx], ps[idx]
        for name, a in (("gt_semantics", g), ("pred_semantics", p)):  # range checks on the hidden voxels
            if a.size and (int(a.min()) < 0 or int(a.max()) >= self.num_classes):
                bad = np.unique(a[(a < 0) | (a >= self.num_classes)])[:5].tolist()
                raise ValueError(f"{name} has ids {bad} outside the classes 0..{self.num_classes - 1} "
                                 f"on hidden voxels of scene {scene_id!r} frame {t}")
        bins = age_bin(t - last[idx]) if idx.size else np.zeros(0, dtype=np.intp)
        return g, p, bins, t, cam, pose, origin, size

    def _add_hidden(self, scene, g, p, bins, t, cam, pose, origin, size) -> None:
        """Count this frame's hidden voxels and remember its camera-visible centres for later frames."""
        C = self.num_classes
        if g.size:
            code = (bins * C + g.astype(np.intp)) * C + p
            self._hidden_confusion += np.bincount(code, minlength=len(AGE_BINS) * C * C).reshape(-1, C, C)
        if scene.visibility is None:
            scene.visibility = SceneVisibility()
        scene.visibility.add(t, cam, pose, origin, size)

    def _open_scene(self, scene_id) -> _SceneTracks:
        if self._scene is not None and self._scene.scene_id == scene_id:
            return self._scene
        if scene_id in self._finished:
            raise ValueError(f"scene {scene_id!r} reappears after another scene started; "
                             "frames of a scene must be consecutive")
        if self._scene is not None:
            self._close_scene()
        C = self.num_classes
        self._scene = _SceneTracks(scene_id, confusion=np.zeros((C, C), dtype=np.int64))
        return self._scene

    def _class_sums(self, s: _SceneTracks) -> tuple[np.ndarray, np.ndarray, float]:
        """Per gt class (C,) AQ numerators and track counts of a scene, and its AQ sum."""
        C = self.num_classes
        sums, counts = np.zeros(C, dtype=np.float64), np.zeros(C, dtype=np.int64)
        per_track = s.track_aq()
        classes = s.track_classes()
        for g, v in per_track.items():
            c = classes[g]
            sums[c] += v
            counts[c] += 1
        return sums, counts, sum(per_track.values())

    def _close_scene(self) -> None:
        """Fold the open scene into the pooled sums and drop its track tables."""
        s = self._scene
        class_sums, class_counts, aq_sum = self._class_sums(s)
        if self.keep_per_scene:
            self._scene_summaries.append(self._scene_summary(s, aq_sum))
        self._class_aq_sum += class_sums
        self._class_n_gt += class_counts
        self._confusion += s.confusion
        self._aq_sum += aq_sum
        self._n_gt += len(s.gt)
        self._aq1_sum += s.aq1_sum
        self._n_gt_1 += s.n_gt_1
        self._finished.add(s.scene_id)
        self._scene = None

    def _scene_summary(self, s: _SceneTracks, aq_sum: float) -> dict:
        seg = _segmentation_scores(s.confusion, self.free_class, self.thing_classes, self._stuff)
        aq = aq_sum / len(s.gt) if s.gt else 0.0
        aq1 = s.aq1_sum / s.n_gt_1 if s.n_gt_1 else 0.0
        return {"scene": s.scene_id, "frames": s.frames, "num_gt_tracks": len(s.gt),
                "num_pred_tracks": len(s.pred), "AQ": aq, "AQ_1": aq1, "mIoU": seg["mIoU"],
                "STQ": math.sqrt(seg["mIoU"] * aq), "STQ_1": math.sqrt(seg["mIoU"] * aq1)}

    # ------------------------------------------------------------------ merge
    def merge(self, other: "PanopticTrackingMetrics") -> "PanopticTrackingMetrics":
        """Add the counts of ``other`` (accumulated over other scenes) into this one; returns self.

        For reducing the metrics of ranks that evaluated disjoint scenes. Both
        open scenes are closed first (a later frame of one of them is an error).
        Raises ValueError when the two were set up differently or share a scene.
        """
        if not isinstance(other, PanopticTrackingMetrics):
            raise TypeError(f"can only merge PanopticTrackingMetrics, got {type(other).__name__}")
        setup = ("num_classes", "thing_classes", "free_class", "ignore_index", "protocol", "keep_per_scene",
                 "hidden")
        differ = [a for a in setup if getattr(self, a) != getattr(other, a)]
        if differ:
            raise ValueError(f"cannot merge metrics set up differently: {differ}")
        for m in (self, other):
            if m._scene is not None:
                m._close_scene()
        overlap = self._finished & other._finished
        if overlap:
            raise ValueError(f"scenes {sorted(map(str, overlap))[:3]} were scored by both metrics")
        self._confusion += other._confusion
        self._aq_sum += other._aq_sum
        self._n_gt += other._n_gt
        self._aq1_sum += other._aq1_sum
        self._n_gt_1 += other._n_gt_1
        self._frames += other._frames
        self._finished |= other._finished
        self._scene_summaries += other._scene_summaries
        self._class_aq_sum += other._class_aq_sum
        self._class_n_gt += other._class_n_gt
        self._hidden_confusion += other._hidden_confusion
        return self

    # ---------------------------------------------------------------- compute
    def compute(self) -> dict:
        """The scores so far (values in [0, 1]); the open scene is included provisionally.

        Keys: STQ, AQ, SQ, STQ_1, AQ_1, mIoU, mIoU_things, mIoU_stuff, IoU,
        per_class_IoU (list by class id, None for classes without gt voxels),
        per_class_AQ (list by class id: AQ over the gt tracks of that thing
        class, None for stuff classes and classes without gt tracks; a gt
        track's class is the gt class of most of its voxels),
        per_class_num_gt_tracks, thing_classes, class_names, free_class,
        protocol, and the counts num_frames, num_scenes, num_gt_tracks,
        num_gt_tracks_1 (per-frame), num_voxels. With
        ``per_scene=True`` also ``per_scene``: one summary dict per scene. With
        ``hidden=True`` also mIoU_hidden, IoU_hidden, per_class_IoU_hidden,
        num_hidden_voxels and mIoU_hidden_by_age ({"1-2" | "3-5" | "6+": {mIoU, IoU,
        num_voxels}}).
        """
        confusion = self._confusion.copy()
        aq_sum, n_gt = self._aq_sum, self._n_gt
        aq1_sum, n_gt_1 = self._aq1_sum, self._n_gt_1
        scenes = len(self._finished)
        summaries = list(self._scene_summaries)
        class_aq, class_n = self._class_aq_sum.copy(), self._class_n_gt.copy()
        s = self._scene
        if s is not None:
            open_class_sums, open_class_counts, open_sum = self._class_sums(s)
            class_aq += open_class_sums
            class_n += open_class_counts
            confusion += s.confusion
            aq_sum += open_sum
            n_gt += len(s.gt)
            aq1_sum += s.aq1_sum
            n_gt_1 += s.n_gt_1
            scenes += 1
            if self.keep_per_scene:
                summaries.append(self._scene_summary(s, open_sum))
        seg = _segmentation_scores(confusion, self.free_class, self.thing_classes, self._stuff)
        aq = aq_sum / n_gt if n_gt else 0.0
        aq1 = aq1_sum / n_gt_1 if n_gt_1 else 0.0
        out = {
            "STQ": math.sqrt(seg["mIoU"] * aq),
            "AQ": aq,
            "SQ": seg["mIoU"],
            "STQ_1": math.sqrt(seg["mIoU"] * aq1),
            "AQ_1": aq1,
            **seg,
            "class_names": list(self.class_names),
            "free_class": self.free_class,
            "protocol": self.protocol,
            "num_frames": self._frames,
            "num_scenes": scenes,
            "num_gt_tracks": n_gt,
            "num_gt_tracks_1": n_gt_1,
            "num_voxels": int(confusion.sum()),
            "thing_classes": list(self.thing_classes),
            "per_class_AQ": [float(class_aq[c] / class_n[c]) if class_n[c] and self._is_thing[c] else None
                             for c in range(self.num_classes)],
            "per_class_num_gt_tracks": [int(class_n[c]) for c in range(self.num_classes)],
        }
        if self.keep_per_scene:
            out["per_scene"] = summaries
        if self.hidden:
            out.update(hidden_scores(self._hidden_confusion, lambda m: _segmentation_scores(
                m, self.free_class, self.thing_classes, self._stuff)))
        return out


def _segmentation_scores(confusion: np.ndarray, free_class: int, thing_classes, stuff_classes) -> dict:
    """mIoU (all / things / stuff), per-class IoU and binary occupancy IoU from a [gt, pred] matrix."""
    tp = np.diag(confusion).astype(np.float64)
    gt_count = confusion.sum(axis=1)
    union = gt_count + confusion.sum(axis=0) - np.diag(confusion)
    iou = np.divide(tp, union, out=np.zeros_like(tp), where=union > 0)
    has_gt = gt_count > 0
    per_class = [float(iou[c]) if has_gt[c] else None for c in range(confusion.shape[0])]

    def mean(classes):
        cs = [c for c in classes if has_gt[c]]
        return float(np.mean(iou[cs])) if cs else 0.0

    non_free = [c for c in range(confusion.shape[0]) if c != free_class]
    occ = np.ones(confusion.shape[0], dtype=bool)
    occ[free_class] = False
    occ_tp = confusion[np.ix_(occ, occ)].sum()
    occ_fp = confusion[free_class, occ].sum()
    occ_fn = confusion[occ, free_class].sum()
    denom = occ_tp + occ_fp + occ_fn
    return {
        "mIoU": mean(non_free),
        "mIoU_things": mean(thing_classes),
        "mIoU_stuff": mean(stuff_classes),
        "IoU": float(occ_tp / denom) if denom else 0.0,
        "per_class_IoU": per_class,
    }
