"""sgetaichi: camera-based 4D panoptic occupancy tracking with Streaming Gaussian Encoding.

Built on :mod:`engine` (the Taichi Gaussian field) and torch. Subpackages:
``data`` (readers, synthetic world, sampling), ``models`` (encoders, decoders,
losses), ``metrics`` (STQ, AQ, mIoU).
"""
__version__ = "0.1.0"
