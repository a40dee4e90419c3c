"""Streaming inference: frames through a model in scene order, one JSON line per frame.

:func:`stream` runs the validation scenes (with ``loop``, again and again), carries the
model's state within a scene and resets it at each scene start, and yields a record
per frame::

    scene, scene_frame, frame, n_slots, n_kept, n_fresh, mean_confidence, rss_mb, ms, finite

``frame`` counts every frame streamed since the start (over loops). :class:`JsonlLog`
appends records one whole line at a time and, on resume, drops a torn last line, so
a killed run continues from the last frame it wrote: :func:`stream` with ``start=N``
replays the scene that frame N belongs to from its first frame, silently, so the state
it continues with is exactly the state of an unbroken run (evaluation draws are fixed).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import torch

from .training.batch import to_device
from .training.evaluate import scene_sequences


def rss_mb() -> float:
    """Resident memory of this process in MiB (Linux /proc; falls back to the peak from ``resource``)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def release_free_memory() -> bool:
    """Hand the C heap's free pages back to the OS (glibc ``malloc_trim``); False where unavailable.

    Tensors of a frame are freed when the next frame starts, but glibc keeps freed heap pages,
    and its adaptive mmap threshold moves large buffers from mmap (returned at free) onto the
    heap after the first ones are freed; over thousands of frames the kept pages add up as a
    slow climb of resident memory with no live object behind it. Trimming at each scene start
    returns them.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    trim(0)
    return True


def state_stats(state, num_slots: int) -> dict:
    """n_slots, n_kept, n_fresh, mean_confidence of sample 0 of a ModelState (per-frame: all fresh)."""
    enc = getattr(state, "encoder", None)
    slots = getattr(enc, "slots", None)
    if not slots or slots[0] is None:
        return {"n_slots": num_slots, "n_kept": 0, "n_fresh": num_slots, "mean_confidence": None}
    st = enc.stats[0]
    return {"n_slots": len(slots[0]), "n_kept": st["kept"], "n_fresh": st["fresh"],
            "mean_confidence": round(st["mean_confidence"], 6)}


def _finite(outputs, pred: dict) -> bool:
    """Whether the frame's Gaussians, last class logits, mask features and prediction are all finite."""
    g, dec = outputs.gaussians, outputs.decoder
    tensors = [g.means, g.scales, g.opacities, dec.class_logits[-1], dec.mask_feats]
    return all(bool(torch.isfinite(t).all()) for t in tensors) and \
        all(bool(torch.isfinite(v.float()).all()) for v in pred.values())


def stream(model, dataset, collate, device, frames: int | None = None, loop: bool = False, start: int = 0,
           amp=None, on_prediction=None, trim_memory: bool = True):
    """Yield one record (dict) per frame from frame ``start`` on; see the module docstring.

    Args:
        model: an OccupancyModel (put in eval mode here).
        dataset: a frame dataset (clip_len None) of one split.
        frames: stop after this many frames in all (counting from frame 0), or None: one pass
            (with ``loop``, forever).
        start: the first frame to yield; frames of its scene before it are replayed unlogged.
        on_prediction: optional ``f(item, pred)`` per yielded frame (e.g. save the prediction).
        trim_memory: return the C heap's free pages to the OS at each scene start
            (:func:`release_free_memory`).
    """
    from contextlib import nullcontext

    seqs = [(s, ix) for s, ix in scene_sequences(dataset) if ix]
    if not seqs:
        raise ValueError("stream: the dataset has no frames")
    num_slots = int(model.cfg["encoder"]["fine"]["num_queries"])
    model.eval()
    frame = 0
    while True:
        for scene, indices in seqs:
            if frames is not None and frame >= frames:
                return
            if frame + len(indices) <= start:  # a whole scene before the resume point
                frame += len(indices)
                continue
            state = None
            if trim_memory:
                release_free_memory()
            for k, i in enumerate(indices):
                if frames is not None and frame >= frames:
                    return
                item = dataset[i]
                batch = to_device(collate([item]), device)
                t0 = time.perf_counter()
                with torch.no_grad(), (amp() if amp is not None else nullcontext()):
                    outputs, state = model(batch, state)
                    pred, state = model.predict(outputs, state)
                ms = (time.perf_counter() - t0) * 1000.0
                if frame >= start:
                    if on_prediction is not None:
                        on_prediction(item, pred)
                    yield {"scene": scene, "scene_frame": k, "frame": frame, **state_stats(state, num_slots),
                           "rss_mb": round(rss_mb(), 2), "ms": round(ms, 3), "finite": _finite(outputs, pred)}
                frame += 1
        if not loop:
            return


class JsonlLog:
    """An append-only JSON-lines file that survives a kill: whole lines, flushed and fsynced.

    ``JsonlLog(path, resume=True)`` keeps the complete lines already there (a torn last
    line, from a kill mid-write, is cut off) and reports how many (:attr:`count`);
    ``resume=False`` refuses to overwrite a non-empty file.
    """

    def __init__(self, path, resume: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.count = 0
        if self.path.exists() and self.path.stat().st_size > 0:
            if not resume:
                raise FileExistsError(f"{self.path} exists and is not empty: pass --resume to continue it, "
                                      "or choose another --out")
            self.count = self._repair()
        self._f = open(self.path, "a", encoding="utf-8")

    def _repair(self) -> int:
        data = self.path.read_bytes()
        keep = data[: data.rfind(b"\n") + 1]
        good, lines = 0, keep.splitlines(keepends=True)
        for line in lines:
            try:
                json.loads(line)
            except ValueError:
                break
            good += 1
        keep = b"".join(lines[:good])
        if len(keep) != len(data):
            with open(self.path, "r+b") as f:
                f.truncate(len(keep))
        return good

    def write(self, record: dict) -> None:
        self._f.write(json.dumps(record, separators=(",", ":")) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())
        self.count += 1

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_log(path) -> list[dict]:
    """The records of a stream log."""
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def memory_summary(records: list[dict], early: int = 100, window: int = 100) -> dict:
    """RSS growth over each process's run (after its first frames), slot counts, finiteness.

    A resumed log holds several processes' runs (the ``run`` field, 0 for logs without
    one); resident memory is only comparable within one process, so growth is per run.
    In a run of ``n`` frames the reference frame is the one ``s = min(early, n // 2)``
    frames in (the first frames are the allocator's warm-up; a run shorter than
    ``2 * early`` frames is measured over its second half), and
    ``rss_growth_pct`` compares that single frame with the last, as the soak criterion
    is written. A frame's RSS swings by a few percent with the allocator's timing, so
    each run also gives ``rss_growth_pct_median``: the median of the ``w`` frames from
    the reference frame on against the median of the last ``w``, with
    ``w = min(window, (n - s) // 2)`` so that the two windows never share a frame.
    ``compared`` names the frames each figure reads. A run of one frame has no growth
    (None); the summary's figures are the largest over the runs that have one.
    """
    if not records:
        raise ValueError("memory_summary: no records")
    runs: dict = {}
    for r in records:
        runs.setdefault(int(r.get("run", 0)), []).append(r)

    def median(values):
        v = sorted(values)
        return v[len(v) // 2]

    def growth(a, b):
        return 100.0 * (b - a) / a

    per_run = []
    for k, rs in sorted(runs.items()):
        n, last = len(rs), rs[-1]
        row = {"run": k, "frames": [rs[0]["frame"], last["frame"]]}
        if n < 2:   # nothing to compare the frame with
            per_run.append({**row, "rss_mb_at": {str(last["frame"]): last["rss_mb"]}, "rss_growth_pct": None,
                            "rss_mb_median": None, "rss_growth_pct_median": None, "compared": None})
            continue
        s = min(early, n // 2)
        w = max(1, min(window, (n - s) // 2))
        first = rs[s]
        m0 = median(r["rss_mb"] for r in rs[s:s + w])
        m1 = median(r["rss_mb"] for r in rs[n - w:])
        per_run.append({**row, "rss_mb_at": {str(first["frame"]): first["rss_mb"], str(last["frame"]): last["rss_mb"]},
                        "rss_growth_pct": growth(first["rss_mb"], last["rss_mb"]),
                        "rss_mb_median": {"early": m0, "late": m1},
                        "rss_growth_pct_median": growth(m0, m1),
                        "compared": {"single": [first["frame"], last["frame"]],
                                     "windows": [[rs[s]["frame"], rs[s + w - 1]["frame"]],
                                                 [rs[n - w]["frame"], last["frame"]]]}})

    def largest(key):
        values = [r[key] for r in per_run if r[key] is not None]
        return max(values) if values else None

    return {"frames": len(records), "runs": per_run,
            "rss_growth_pct": largest("rss_growth_pct"),
            "rss_growth_pct_median": largest("rss_growth_pct_median"),
            "slots_constant": len({r["n_slots"] for r in records}) == 1,
            "all_finite": all(r["finite"] for r in records),
            "median_ms": median(r["ms"] for r in records)}
