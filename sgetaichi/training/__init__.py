"""Training and evaluation loops, one small module per job.

- :mod:`.components`: what the loops build from a config (model, datasets, collate).
- :mod:`.trainer`: the two-stage trainer ("single" then "multi").
- :mod:`.evaluate`: streaming evaluation of whole scenes.
- :mod:`.checkpoint`: atomic checkpoints and exact resume.
- :mod:`.distributed`: torchrun / DDP set-up, sharding, reductions.
- :mod:`.augment`: the 3D flip / rotation of the single-frame stage.
- :mod:`.run`: what tools/train.py and tools/test.py do; :mod:`.grid_check` (model.grid
  against the data's), :mod:`.weights` (checkpoint weights for evaluation),
  :mod:`.eval_data` (the evaluation dataset of a config).
- :mod:`.schedule`, :mod:`.ema`, :mod:`.sampler`, :mod:`.batch`, :mod:`.logging`.
"""
from .components import Components
from .evaluate import evaluate
from .trainer import Trainer

__all__ = ["Components", "Trainer", "evaluate"]
