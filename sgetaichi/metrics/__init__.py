"""Metrics of 4D panoptic occupancy tracking: STQ, AQ, STQ_1, AQ_1, mIoU, IoU.

``PanopticTrackingMetrics`` streams frames in scene order; ``format_table``
prints its results like the paper's Table; ``save_prediction`` /
``load_prediction`` are the prediction file format that ``tools/eval_predictions.py``
scores; :mod:`sgetaichi.metrics.offline` is that scoring of a prediction folder.
"""
from .panoptic_tracking import PROTOCOLS, PanopticTrackingMetrics
from .predictions import load_prediction, prediction_path, save_prediction
from .report import format_hidden, format_per_scene, format_table

__all__ = ["PROTOCOLS", "PanopticTrackingMetrics", "format_table", "format_per_scene", "format_hidden",
           "save_prediction", "load_prediction", "prediction_path"]
