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
    with pytest.raises((RuntimeError, engine.BackendUnavailableError)):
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
    r = run_py("""
        import engine
        from engine._runtime import ensure_init
        assert engine.current_arch() is None
        print('ARCH', ensure_init())
    """)
    assert "ARCH cpu" in r.stdout or "ARCH cuda" in r.stdout, r.stdout + r.stderr
