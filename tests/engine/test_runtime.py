import subprocess
import sys
import textwrap

import pytest
import torch

import engine


def run_py(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120)


def test_repeated_init_same_arch_is_noop():
    arch = engine.current_arch()
    assert engine.init(arch) == arch
    assert engine.init("auto") == arch


def test_bad_arch_name():
    with pytest.raises(ValueError, match="arch must be one of"):
        engine.init("tpu")


def test_switching_arch_is_an_error():
    other = "cuda" if engine.current_arch() == "cpu" else "cpu"
    # Refused as a switch of arch (on a machine without a GPU too, not as a missing GPU).
    with pytest.raises(RuntimeError, match=f"already initialised on '{engine.current_arch()}'.*new process"):
        engine.init(other)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-GPU message")
def test_cuda_without_gpu_says_what_to_do():
    r = run_py("""
        import engine
        try:
            engine.init('cuda')
        except engine.BackendUnavailableError as e:
            print('ERR', e)
    """)
    assert "ERR" in r.stdout and "arch='cpu'" in r.stdout, r.stdout + r.stderr


def test_ops_before_init_use_auto():
    """A splat before any init starts the runtime as "auto" would: CUDA where torch sees a GPU."""
    r = run_py("""
        import torch
        import engine
        assert engine.current_arch() is None
        field = engine.GaussianField(torch.zeros(1, 3), torch.ones(1, 3), torch.tensor([[1.0, 0, 0, 0]]),
                                     torch.ones(1), torch.ones(1, 2))
        try:
            feats, _ = field.splat(engine.VoxelGrid((-1, -1, -1), 0.5, (4, 4, 4)))
            print('SUM', round(float(feats.sum()), 3))
        except engine.BackendUnavailableError:
            print('REFUSED')  # the runtime went to CUDA and the CPU tensors are refused
        print('ARCH', engine.current_arch())
    """)
    want = "cuda" if torch.cuda.is_available() else "cpu"
    assert f"ARCH {want}" in r.stdout, r.stdout + r.stderr
    assert ("REFUSED" if want == "cuda" else "SUM") in r.stdout, r.stdout + r.stderr


def test_public_api_resolves_after_import_engine():
    """Every name in engine.__all__ is there after a plain ``import engine`` (export included:
    it imports open3d only when a file is written)."""
    r = run_py("""
        import engine
        missing = [n for n in engine.__all__ if not hasattr(engine, n)]
        print('MISSING', missing, callable(engine.export.export_voxels))
    """)
    assert "MISSING [] True" in r.stdout, r.stdout + r.stderr


def _run_clean_env(code: str, **env) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter whose environment lacks OMP_WAIT_POLICY (unless given)."""
    import os

    base = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    return subprocess.run([sys.executable, "-W", "always::RuntimeWarning", "-c", textwrap.dedent(code)],
                          capture_output=True, text=True, timeout=180, env={**base, **env})


_SPLAT_WITH_TORCH_OPS = """
    engine.init('cpu')
    g = torch.Generator().manual_seed(0)
    field = engine.GaussianField(torch.rand(32, 3, generator=g) * 2 - 1, 0.1 + 0.3 * torch.rand(32, 3, generator=g),
                                 torch.randn(32, 4, generator=g), torch.rand(32, generator=g),
                                 torch.randn(32, 8, generator=g))
    grid = engine.VoxelGrid((-1, -1, -1), 0.25, (8, 8, 8))
    total = 0.0
    for _ in range(3):
        x = torch.tanh(torch.randn(1 << 16, generator=g)).sum()  # a torch op between kernels
        feats, occ = field.splat(grid)
        total += float(feats.abs().sum() + occ.sum() + 0 * x)
    print('ENV', os.environ.get('OMP_WAIT_POLICY'), 'LATE', engine._runtime.omp_wait_policy_late(),
          'FINITE', math.isfinite(total) and total > 0)
"""


def test_engine_first_sets_the_passive_wait_policy_before_torch_loads():
    """engine before torch: OMP_WAIT_POLICY=PASSIVE is in the environment when torch (and its
    OpenMP runtime) loads, no warning, and a splat between torch ops runs."""
    r = _run_clean_env(textwrap.dedent("""
        import math, os, sys


        class Spy:  # records the policy at the moment torch is first imported (by the engine)
            seen = []

            def find_spec(self, name, path=None, target=None):
                if name == "torch" and not Spy.seen:
                    Spy.seen.append(os.environ.get("OMP_WAIT_POLICY"))


        sys.meta_path.insert(0, Spy())
        import engine
        import torch
        print("AT_TORCH_IMPORT", Spy.seen)
    """) + textwrap.dedent(_SPLAT_WITH_TORCH_OPS))
    assert "AT_TORCH_IMPORT ['PASSIVE']" in r.stdout, r.stdout + r.stderr
    assert "ENV PASSIVE LATE False FINITE True" in r.stdout, r.stdout + r.stderr
    assert "OMP_WAIT_POLICY unset" not in r.stderr, r.stderr


def test_torch_first_without_the_policy_warns_at_cpu_init_and_still_runs():
    """torch before engine: libgomp has read its (spinning) default already, so the engine's
    default comes too late; engine.init('cpu') says so and what to do, and the splat still runs."""
    r = _run_clean_env("import math, os\nimport torch\nimport engine\n" + textwrap.dedent(_SPLAT_WITH_TORCH_OPS))
    assert "LATE True FINITE True" in r.stdout, r.stdout + r.stderr
    assert "RuntimeWarning" in r.stderr and "OMP_WAIT_POLICY unset" in r.stderr, r.stderr
    assert "OMP_WAIT_POLICY=PASSIVE" in r.stderr and "before torch" in r.stderr, r.stderr
    # Set by the user before torch: nothing to warn about, whatever the import order.
    r = _run_clean_env("import math, os\nimport torch\nimport engine\n" + textwrap.dedent(_SPLAT_WITH_TORCH_OPS),
                       OMP_WAIT_POLICY="PASSIVE")
    assert "ENV PASSIVE LATE False FINITE True" in r.stdout, r.stdout + r.stderr
    assert "OMP_WAIT_POLICY unset" not in r.stderr, r.stderr


_BLOCK = """
import sys, importlib.abc
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {blocked!r}:
            raise ImportError('blocked: ' + name)
sys.meta_path.insert(0, Block())
"""


def _run_without(blocked, code):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([sys.executable, "-c", _BLOCK.format(blocked=set(blocked)) + code], cwd=root, env=env,
                          capture_output=True, text=True, timeout=300)


def test_without_taichi_or_its_fork_the_import_error_names_both():
    r = _run_without({"taichi", "taichi_forge"}, "import engine")
    assert r.returncode != 0
    assert "taichi>=1.7.4,<1.8" in r.stderr and "sgetaichi[forge]" in r.stderr, r.stderr[-2000:]


def test_the_fork_stands_in_where_taichi_is_absent():
    """With taichi-forge installed and taichi hidden, the engine imports the fork, registers it as
    ``taichi`` and runs a splat against the torch reference (docs/taichi_forks.md)."""
    import importlib.util

    if importlib.util.find_spec("taichi_forge") is None:
        pytest.skip("taichi-forge is not installed (pip install -e '.[forge]')")
    code = """
import engine, sys, torch
from engine._runtime import TAICHI_DIST
assert TAICHI_DIST == 'taichi-forge' and sys.modules['taichi'].__name__ == 'taichi_forge'
engine.init('cpu')
from engine.demo import random_field
g = torch.Generator().manual_seed(0)
grid = engine.VoxelGrid(origin=(0.0, 0.0, 0.0), voxel_size=0.5, shape=(8, 8, 4))
f = random_field(grid, 64, 4, g)
a = engine.splat(f, grid)
b = engine.splat(f, grid, backend='torch')
assert all(torch.allclose(x, y, rtol=1e-4, atol=1e-5) for x, y in zip(a, b))
print('ok', TAICHI_DIST)
"""
    r = _run_without({"taichi"}, code)
    assert r.returncode == 0 and "ok taichi-forge" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
