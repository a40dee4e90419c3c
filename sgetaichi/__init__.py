"""sgetaichi: camera-based 4D panoptic occupancy tracking with Streaming Gaussian Encoding.

Built on :mod:`engine` (the Taichi Gaussian field) and torch. Subpackages:
``data`` (readers, synthetic world, sampling), ``models`` (encoders, decoders,
losses), ``metrics`` (STQ, AQ, mIoU).
"""
import os

# The same process-wide defaults as engine/_runtime.py, set here too because the
# system's modules import torch before engine: they only take effect before torch
# (OpenMP) and taichi are first imported. Users may override both.
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")  # no network version check at ti.init
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")   # spinning OpenMP workers starve Taichi's threads
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")    # huge pages for big tensors: fewer page faults

__version__ = "0.1.0"
