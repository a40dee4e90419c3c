"""tools/engine_demo.py at small scale (run as a user runs it): every file is written and readable."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_engine_demo_small(tmp_path):
    o3d = pytest.importorskip("open3d", reason="open3d (the export extra) is not installed")
    import cv2

    r = subprocess.run([sys.executable, str(ROOT / "tools" / "engine_demo.py"), "--small", "--out", str(tmp_path),
                        "--channels", "8", "--ellipsoids", "20", "--threshold", "0.3", "--arch", "cpu"],
                       capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    paths = {k: tmp_path / f for k, f in (("voxels", "voxels.ply"), ("gaussians", "gaussians.ply"),
                                          ("ellipsoids", "ellipsoids.ply"), ("bev", "bev.png"),
                                          ("summary", "summary.json"))}
    summary = json.loads(paths["summary"].read_text())
    assert all(Path(p).is_file() for p in paths.values())
    assert json.loads(Path(paths["summary"]).read_text())["gaussians"] == 256
    assert summary["voxels_above_threshold"] > 0
    pc = o3d.io.read_point_cloud(str(paths["voxels"]))
    assert len(pc.points) == summary["voxels_above_threshold"]
    assert len(o3d.io.read_point_cloud(str(paths["gaussians"])).points) == 256
    assert len(o3d.io.read_triangle_mesh(str(paths["ellipsoids"])).vertices) > 20
    img = cv2.imread(str(paths["bev"]))
    assert img is not None and img.shape[2] == 3 and img.shape[0] >= 50
    assert (img.reshape(-1, 3).max(axis=1) > 0).mean() > 0.05  # something is drawn
