"""tools/stream.py: one JSON line per frame, flat slots, scene resets, and an exact resume after a kill."""
import ctypes.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON", "OMP_NUM_THREADS": "1"}
K, M = 128, 32
SGE_TEST_MODEL = {  # cpu_tiny_sge on the "test" preset's grid, shrunk to take seconds
    "grid": {"pc_range": [-16.0, -16.0, -1.0, 16.0, 16.0, 5.4]},
    "encoder": {"coarse": {"num_queries": 16}, "fine": {"num_queries": K}, "streaming": {"num_new": M}},
    "decoder": {"instance_queries": 8, "semantic_queries": 8},
}
VOLATILE = ("rss_mb", "ms", "run")   # measured, or which process wrote the line


def run(*args, check=True, timeout=600):
    r = subprocess.run([sys.executable, *args], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout)
    if check:
        assert r.returncode == 0, r.stdout + r.stderr
    return r


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    base = tmp_path_factory.mktemp("stream")
    world = base / "world"
    run("tools/make_synthetic.py", "--preset", "test", "--format", "nuscenes", "--out", str(world), "--seed", "0",
        "--quiet", "--arch", "cpu")
    cfg = base / "sge_test.yaml"
    cfg.write_text(yaml.safe_dump({"_base_": str(ROOT / "configs" / "cpu_tiny_sge.yaml"),
                                   "data": {"root": str(world)}, "model": SGE_TEST_MODEL,
                                   "train": {"num_threads": 1}}))
    return base, world, cfg


def stream(cfg, world, out, *extra, check=True):
    return run("tools/stream.py", str(cfg), "none", "--root", str(world), "--split", "val", "--out", str(out),
               "--ti-arch", "cpu", *extra, check=check)


def records(out):
    lines = (Path(out) / "stream.jsonl").read_text().splitlines()
    return [json.loads(x) for x in lines]


def test_stream_loops_with_a_constant_budget_and_resets_at_scene_start(setup):
    base, world, cfg = setup
    out = base / "clean"
    r = stream(cfg, world, out, "--frames", "7", "--loop")
    # no Taichi start-up lines ("[Taichi] version ...", "Starting on arch") in a tool's output
    assert not [line for line in r.stdout.splitlines() if line.startswith("[Taichi]")], r.stdout[:2000]
    assert "Graphical python shell" not in r.stdout + r.stderr
    recs = records(out)
    assert [r["frame"] for r in recs] == list(range(7))
    # the test world has one val scene of 4 frames: the loop restarts it, and the state with it
    assert [r["scene_frame"] for r in recs] == [0, 1, 2, 3, 0, 1, 2]
    assert all(r["n_slots"] == K and r["n_kept"] + r["n_fresh"] == K and r["finite"] for r in recs)
    assert [r["n_kept"] == 0 for r in recs] == [True, False, False, False, True, False, False]
    assert all(r["n_fresh"] >= M for r in recs)
    assert all(0.0 <= r["mean_confidence"] <= 1.0 for r in recs)
    # the second pass over the scene repeats the first exactly (evaluation draws are fixed)
    strip = [{k: v for k, v in r.items() if k not in VOLATILE + ("frame",)} for r in recs]
    assert strip[4:7] == strip[0:3]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 7 and summary["slots_constant"] and summary["all_finite"]
    # 7 frames: growth from frame 3 to 6, not frame 6 against itself; and where the run came from
    assert summary["runs"][0]["compared"]["single"] == [3, 6]
    assert summary["provenance"]["config"] == str(cfg) and summary["provenance"]["overrides"][-1] == f"data.root={world}"
    # an existing log is not overwritten without --resume
    r = stream(cfg, world, out, "--frames", "7", "--loop", check=False)
    assert r.returncode == 2 and "--resume" in r.stderr and "Traceback" not in r.stderr


def test_killed_stream_resumes_from_its_last_line(setup):
    base, world, cfg = setup
    clean = records(base / "clean")
    out = base / "killed"
    cmd = [sys.executable, "tools/stream.py", str(cfg), "none", "--root", str(world), "--split", "val",
           "--out", str(out), "--ti-arch", "cpu", "--frames", "7", "--loop"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    log = out / "stream.jsonl"
    deadline = time.time() + 300
    while time.time() < deadline and (not log.exists() or len(log.read_text().splitlines()) < 2):
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(log.read_text().splitlines())
    assert 2 <= done < 7
    with open(log, "a") as f:   # a kill in the middle of a write leaves a torn line
        f.write('{"scene": "scene-00')
    r = stream(cfg, world, out, "--frames", "7", "--loop", "--resume")
    assert f"resuming after frame {done - 1}" in r.stdout
    recs = records(out)
    assert [x["frame"] for x in recs] == list(range(7))
    assert [x["run"] for x in recs] == [0] * done + [1] * (7 - done)
    summary = json.loads((out / "summary.json").read_text())
    assert [r["run"] for r in summary["runs"]] == [0, 1] and summary["runs"][1]["frames"] == [done, 6]
    strip = lambda rs: [{k: v for k, v in x.items() if k not in VOLATILE} for x in rs]  # noqa: E731
    assert strip(recs) == strip(clean)


def test_release_free_memory_returns_freed_heap_pages():
    """malloc_trim is found and called (glibc); freed small-block heap pages go back to the OS."""
    import ctypes

    from sgetaichi.streaming import release_free_memory, rss_mb

    if not ctypes.util.find_library("c"):
        pytest.skip("no C library to trim (not glibc)")
    # many small blocks on the heap (below the mmap threshold), the last one kept: the heap's
    # top is in use, so free() alone cannot shrink it and the freed pages stay resident
    blocks = [ctypes.create_string_buffer(4096) for _ in range(40000)]   # ~160 MiB
    for b in blocks:
        ctypes.memset(b, 1, 4096)
    keep = blocks[-1]
    del blocks, b
    held = rss_mb()
    assert release_free_memory() is True
    assert rss_mb() < held - 100
    del keep


def test_memory_summary_compares_single_frames_and_window_medians_per_run():
    from sgetaichi.streaming import memory_summary

    # run 0: 300 frames whose RSS alternates 100/110 and climbs 10% over the run; run 1 (a resume) is flat
    recs = [{"frame": i, "run": 0, "rss_mb": (100.0 if i % 2 else 110.0) * (1 + 0.1 * i / 299), "n_slots": 8,
             "finite": True, "ms": 1.0} for i in range(300)]
    recs += [{"frame": 300 + i, "run": 1, "rss_mb": 50.0, "n_slots": 8, "finite": True, "ms": 2.0}
             for i in range(150)]
    s = memory_summary(recs, early=100, window=100)
    r0, r1 = s["runs"]
    assert r0["frames"] == [0, 299] and r1["frames"] == [300, 449]
    # frame 100 is a high one (110), frame 299 a low one (100): the single-frame figure is noise-driven
    assert r0["rss_growth_pct"] == pytest.approx(100 * (100 * 1.1 - 110 * (1 + 10 / 299)) / (110 * (1 + 10 / 299)))
    assert r0["rss_growth_pct"] < 0
    # the window medians see the climb: frames 100-199 against 200-299, 100 frames apart at 10% per 299
    assert r0["rss_growth_pct_median"] == pytest.approx(100 * 0.1 * 100 / 299, abs=0.3)
    assert r1["rss_growth_pct"] == r1["rss_growth_pct_median"] == 0.0
    assert s["rss_growth_pct_median"] == r0["rss_growth_pct_median"] and s["median_ms"] == 1.0
    assert r0["compared"] == {"single": [100, 299], "windows": [[100, 199], [200, 299]]}
    # run 1 (150 frames, under 2 x 100): its second half, in two windows that share no frame
    assert r1["compared"] == {"single": [375, 449], "windows": [[375, 411], [413, 449]]}
    with pytest.raises(ValueError, match="no records"):
        memory_summary([])


def test_a_short_run_reports_its_growth_not_a_frame_against_itself():
    """An 80-frame stream (the tiny val split) is shorter than the 100 frames of warm-up: the figures
    compare its middle with its end, and the single-frame and window figures agree on a steady climb."""
    from sgetaichi.streaming import memory_summary

    recs = [{"frame": i, "rss_mb": 500.0 + i, "n_slots": 8, "finite": True, "ms": 1.0} for i in range(80)]
    s = memory_summary(recs)
    (r,) = s["runs"]
    assert r["compared"] == {"single": [40, 79], "windows": [[40, 59], [60, 79]]}
    assert s["rss_growth_pct"] == pytest.approx(100 * 39 / 540)
    assert s["rss_growth_pct_median"] == pytest.approx(100 * 20 / 550)
    assert s["rss_growth_pct"] > 0 and s["rss_growth_pct_median"] > 0
    # flat memory is no growth by either figure; a single frame has none to report
    flat = memory_summary([{**x, "rss_mb": 500.0} for x in recs])
    assert flat["rss_growth_pct"] == flat["rss_growth_pct_median"] == 0.0
    one = memory_summary(recs[:1])
    assert one["rss_growth_pct"] is None and one["rss_growth_pct_median"] is None and one["runs"][0]["compared"] is None
