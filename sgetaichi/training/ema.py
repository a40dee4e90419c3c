"""Exponential moving average of a model's parameters and buffers."""
from __future__ import annotations

import copy

import torch


class ModelEMA:
    """``ema = decay * ema + (1 - decay) * model`` after each optimiser step.

    For the first ``start_iter`` updates the EMA copies the weights instead (as mmengine's
    EMA hook with ``begin_iter``: an average that starts from the random initialisation is
    dominated by it for ~1/(1 - decay) steps; LaGS starts at step 3000 with decay 0.999).
    With ``warmup`` the decay then ramps as ``min(decay, (1 + n) / (10 + n))``, n = the
    updates since ``start_iter``, for the same reason. Buffers (e.g. BatchNorm statistics)
    are copied, not averaged. ``updates`` counts every update, copies included, and is
    saved, so a resumed run continues the same sequence.
    """

    def __init__(self, model: torch.nn.Module, decay: float = 0.9998, warmup: bool = True, start_iter: int = 0):
        self.module = copy.deepcopy(model).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)
        self.decay = float(decay)
        self.warmup = bool(warmup)
        self.start_iter = int(start_iter)
        if self.start_iter < 0:
            raise ValueError(f"train.ema.start_iter must be >= 0, got {start_iter}")
        self.updates = 0

    def current_decay(self) -> float:
        """The decay the next update uses: 0 (a copy) before ``start_iter``, else ``decay`` (ramped)."""
        n = self.updates - self.start_iter
        if n < 0:
            return 0.0
        if not self.warmup:
            return self.decay
        return min(self.decay, (1.0 + n) / (10.0 + n))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        d = self.current_decay()
        self.updates += 1
        src = model.state_dict()
        for name, v in self.module.state_dict().items():
            s = src[name].detach()
            if v.dtype.is_floating_point and d > 0.0:
                v.mul_(d).add_(s.to(v.dtype), alpha=1.0 - d)
            else:
                v.copy_(s)

    def state_dict(self) -> dict:
        return {"module": self.module.state_dict(), "updates": self.updates, "decay": self.decay}

    def load_state_dict(self, state: dict) -> None:
        self.module.load_state_dict(state["module"])
        self.updates = int(state["updates"])
        self.decay = float(state["decay"])
