"""Every benchmark script runs end to end at a tiny size, at the size it was asked for, prints a table
that reports what its JSON holds, and writes that JSON with its provenance. Timings are never asserted,
and the scripts' own arithmetic (ratios of the times they measured) is not restated here; what is
checked besides are the facts a benchmark measures that must hold on any host (the fast path and its
reference compute the same function)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

CASES = {
    "bench_splat": ["--scale", "small", "--repeats", "1", "--ref-repeats", "1", "--out"],
    "bench_plain_scatter": ["--scale", "small", "--repeats", "1", "--out"],
    "bench_raster": ["--k", "64", "--repeat", "1", "--ref-repeat", "1", "--out"],
    "bench_state": ["--slots", "512", "--new", "128", "--repeat", "2", "--out"],
    "bench_metrics": ["--frames", "2", "--repeats", "1", "--out"],
    "bench_model": ["--skip-paper", "--repeats", "1", "--threads", "1", "--sge-frames", "2", "--cpu-cams", "2",
                    "--clip-len", "1", "--clip-warmup", "1", "--json"],
    "bench_synthetic": ["--presets", "test", "--full-frames", "0", "--json"],
}


def reports(stdout: str, value: float, fmt: str) -> bool:
    """The printed table shows ``value`` as the script formats it."""
    return f"{value:{fmt}}" in stdout


def check_bench_splat(data, out):
    row = data["results"]["small"]
    assert (row["K"], row["C"]) == (1024, 32) and row["pairs"] > 0       # the size asked for
    table = [line.split() for line in out.splitlines()]
    for backend in ("taichi", "torch"):                                   # both timed in the one run
        got = row[backend]
        assert got["forward_s"] > 0 and got["forward_backward_s"] > 0
        printed = next(t for t in table if t[:2] == ["small", backend])
        assert printed[2:4] == [f"{got['forward_s']:.3f}", f"{got['forward_backward_s']:.3f}"], printed
    assert any(t[:3] == ["small", "ratios", ":"] for t in table)
    assert reports(out, row["ratios"]["forward_speedup_vs_torch"], ".1f")


def check_bench_plain_scatter(data, out):
    row = data["results"]["small"]
    assert row["max_relative_difference"] < 1e-3                          # the same function as the sum splat
    assert row["plain_scatter_s"] > 0 and row["engine_sum_forward_s"] > 0
    assert reports(out, row["plain_scatter_s"], ".3f") and reports(out, row["engine_sum_forward_s"], ".3f")


def check_bench_raster(data, out):
    rows = {r["resolution"]: r for r in data["rows"]}
    assert set(rows) == {"800x320", "200x80"} and all(r["K"] == 64 for r in rows.values())
    small = rows["200x80"]
    assert "torch" in small and "torch" not in rows["800x320"]            # the reference at quarter size only
    assert small["max_abs_diff_depth_m"] < 1e-3 and small["max_abs_diff_alpha"] < 1e-3   # the two agree
    for r in rows.values():
        assert reports(out, r["taichi"]["forward_s"], "10.4f")


def check_bench_state(data, out):
    assert (data["config"]["K"], data["config"]["M"]) == (512, 128) and data["config"]["new_slots"] >= 128
    steps = [r["step"] for r in data["results"]]
    assert [r["kind"] for r in data["results"]].count("stage") == 3
    assert any(s.startswith("refresh") for s in steps) and any(s.startswith("with_decoded") for s in steps)
    for r in data["results"]:
        assert r["taichi"]["median_ms"] > 0 and r["torch"]["median_ms"] > 0
        assert r["step"] in out and reports(out, r["taichi"]["median_ms"], "8.2f")
    assert "target: refresh" in out and reports(out, data["target"]["refresh_median_ms"], ".2f")


def check_bench_metrics(data, out):
    assert data["frames"] == 2 and [r["protocol"] for r in data["rows"]] == ["lags", "step"]
    for r in data["rows"]:
        assert 0 < r["AQ"] <= 1 and 0 < r["mIoU"] <= 1 and r["update_cpu_ms_median"] > 0
        assert reports(out, r["update_cpu_ms_median"], "7.2f") and reports(out, r["AQ"], ".3f")


def check_bench_model(data, out):
    assert data["torch_threads"] == 1 and "paper" not in data and {"cpu", "sge_vs_per_frame"} <= set(data)
    assert data["cpu"]["step_seconds"] > 0 and reports(out, data["cpu"]["step_seconds"], "10.3f")
    sge = data["sge_vs_per_frame"]
    assert sge["frames"] == 2 and set(sge["sge_stage_seconds_per_frame"]) == {"state step", "feature-aware EMC"}
    for name in ("per_frame", "streaming"):
        assert sge["median_seconds"][name] > 0 and reports(out, sge["median_seconds"][name], ".3f")
    assert sge["train_step_seconds"]["recipe"]["clip_len"] == 1


def check_bench_synthetic(data, out):
    assert [p["preset"] for p in data["presets"]] == ["test"] and data["presets"][0]["frames_timed"] > 0
    for k in data["kernels"]:
        assert k["taichi_s"] > 0 and k["numpy_s"] > 0 and k["op"] in out


@pytest.mark.parametrize("tool", sorted(CASES))
def test_benchmark_runs_reports_and_writes_json(tool, tmp_path):
    out = tmp_path / f"{tool}.json"
    env = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON", "OMP_WAIT_POLICY": "PASSIVE"}
    r = subprocess.run([sys.executable, str(ROOT / "tools" / f"{tool}.py"), *CASES[tool], str(out)],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    data = json.loads(out.read_text())
    # every benchmark JSON says how it was run: the whole command, commit, versions, threads
    prov = data["provenance"]
    assert prov["command"][0].endswith(f"{tool}.py") and prov["command"][-1] == str(out)
    assert prov["versions"]["torch"] and prov["host"]["cpu_count"] >= 1 and "commit" in prov
    assert not [line for line in r.stdout.splitlines() if line.startswith("[Taichi]")], r.stdout[:2000]
    globals()[f"check_{tool}"](data, r.stdout)
