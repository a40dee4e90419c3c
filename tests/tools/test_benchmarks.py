"""Every benchmark script runs end to end at a tiny size and writes its JSON (timings are never asserted)."""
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


@pytest.mark.parametrize("tool", sorted(CASES))
def test_benchmark_runs_and_writes_json(tool, tmp_path):
    out = tmp_path / f"{tool}.json"
    env = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON", "OMP_WAIT_POLICY": "PASSIVE"}
    r = subprocess.run([sys.executable, str(ROOT / "tools" / f"{tool}.py"), *CASES[tool], str(out)],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    data = json.loads(out.read_text())
    assert data, f"{tool} wrote an empty JSON"
    # every benchmark JSON says how it was run: the whole command, commit, versions, threads
    prov = data["provenance"]
    assert prov["command"][0].endswith(f"{tool}.py") and prov["command"][-1] == str(out)
    assert prov["versions"]["torch"] and prov["host"]["cpu_count"] >= 1 and "commit" in prov
    assert not [line for line in r.stdout.splitlines() if line.startswith("[Taichi]")], r.stdout[:2000]
    if tool == "bench_plain_scatter":
        # The baseline is the same function as the engine's sum-mode splat, and its ratios are consistent.
        row = data["results"]["small"]
        assert row["max_relative_difference"] < 1e-3
        assert row["plain_scatter_over_engine"] == pytest.approx(row["plain_scatter_s"] / row["engine_sum_forward_s"])
        assert row["plain_scatter_over_bandwidth_floor"] == pytest.approx(
            row["plain_scatter_s"] / row["bandwidth_floor_s"])
    if tool == "bench_splat":
        # The floors are derived consistently from what the script measured (no times asserted).
        row = data["results"]["small"]
        assert row["roofline_floor_s"] == max(row["bandwidth_floor_s"], row["pair_gemm_floor_s"])
        assert row["arithmetic_intensity_flop_per_byte"] == pytest.approx(
            2.0 * row["pairs"] * row["C"] / row["output_bytes"])
        assert row["ratios"]["taichi_forward_over_roofline_floor"] == pytest.approx(
            row["taichi"]["forward_s"] / row["roofline_floor_s"])
        assert row["coefficient_slots"] >= row["pairs"] > 0
        # Both backends measured in the one run, and the ratios are taken between them.
        for backend in ("taichi", "torch"):
            got = row[backend]
            for key in ("forward", "forward_backward"):
                assert got[f"{key}_s"] > 0
                assert got[f"{key}_pairs_per_s"] == pytest.approx(row["pairs"] / got[f"{key}_s"])
                assert got[f"{key}_peak_over_output"] == pytest.approx(got[f"{key}_peak_bytes"] / row["output_bytes"])
        assert row["ratios"]["forward_backward_speedup_vs_torch"] == pytest.approx(
            row["torch"]["forward_backward_s"] / row["taichi"]["forward_backward_s"])
        assert row["ratios"]["taichi_forward_over_bandwidth_floor"] == pytest.approx(
            row["taichi"]["forward_s"] / row["bandwidth_floor_s"])
        table = [line.split() for line in r.stdout.splitlines()]
        assert ["small", "taichi"] in [t[:2] for t in table] and ["small", "torch"] in [t[:2] for t in table]
        assert any(t[:3] == ["small", "ratios", ":"] for t in table), r.stdout[-2000:]
    if tool == "bench_state":
        # Both backends timed in the one run; the breakdown and the target are derived from the rows.
        rows = {r["step"].split(" (")[0]: r for r in data["results"]}
        stages = [r for r in data["results"] if r["kind"] == "stage"]
        assert len(stages) == 3 and any(s.startswith("refresh") for s in rows) and any(s.startswith("with_decoded")
                                                                                    for s in rows)
        refresh = next(r for r in data["results"] if r["step"].startswith("refresh"))
        for b in ("taichi", "torch"):
            assert data["glue_ms"][b] == pytest.approx(refresh[b]["median_ms"] - sum(s[b]["median_ms"] for s in stages))
            assert data["glue_cpu_ms"][b] == pytest.approx(
                refresh[b]["cpu_median_ms"] - sum(s[b]["cpu_median_ms"] for s in stages))
        for row in data["results"]:
            assert row["ratio_median"] == pytest.approx(row["torch"]["median_ms"] / row["taichi"]["median_ms"])
        t = data["target"]
        assert t["refresh_median_ms"] == refresh["taichi"]["median_ms"] and t["ratio_median"] == refresh["ratio_median"]
        assert t["met"] == (t["refresh_median_ms"] <= 10.0 and t["ratio_median"] >= 3.0)
        assert data["config"]["K"] == 512 and data["config"]["M"] == 128 and data["config"]["new_slots"] >= 128
        assert "target: refresh" in r.stdout
    if tool == "bench_model":
        # SGE beside the per-frame model in the one run: ratios derived from what it timed.
        sge = data["sge_vs_per_frame"]
        med = sge["median_seconds"]
        assert sge["overhead_pct_median"] == pytest.approx(100 * (med["streaming"] - med["per_frame"]) / med["per_frame"])
        assert set(sge["sge_stage_seconds_per_frame"]) == {"state step", "feature-aware EMC"}
        ts = sge["train_step_seconds"]
        for name in ("per_frame", "streaming"):
            assert ts[name]["recipe_seconds"] == pytest.approx(1100 * ts[name]["single"] + 80 * ts[name]["clip"])
        assert ts["recipe_ratio"] == pytest.approx(ts["streaming"]["recipe_seconds"] / ts["per_frame"]["recipe_seconds"])
