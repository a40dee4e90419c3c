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
