"""Feature-aware ego-motion compensation (EMC) of carried query features.

Geometric EMC moves a carried query's reference point with the ego vehicle (done by
``engine.state``); the feature-aware part lets the query feature know how it moved::

    q <- q + sigmoid(g) * (gamma * MLP_upd([q, MLP_mot(delta)]) + beta),
    (gamma, beta) = MLP_mod([|t|, theta])

``delta`` (K, 3) metres is each slot's displacement by the ego motion, |t| the ego
translation (metres) and theta its rotation angle (radians). FiLM's gamma starts at 1
and beta at 0 (bias init), the gate g at 0, hidden weights with std 0.1, so training
starts near a small, uniform update.
"""
from __future__ import annotations

import torch
from torch import nn


def motion_magnitudes(ego_motion: torch.Tensor) -> torch.Tensor:
    """(4, 4) rigid transform -> (2,) float64 [translation norm (m), rotation angle (rad)]."""
    t = ego_motion.detach().double()
    cos = ((t[0, 0] + t[1, 1] + t[2, 2] - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.stack([t[:3, 3].norm(), torch.arccos(cos)])


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(inplace=True), nn.Linear(h, o))


class FeatureAwareEMC(nn.Module):
    """``forward(q (K, D), delta (K, 3), ego_motion (4, 4)) -> q' (K, D)``."""

    def __init__(self, dim: int, hidden: int | None = None):
        super().__init__()
        h = hidden or dim
        self.mot = _mlp(3, h, dim)
        self.upd = _mlp(2 * dim, h, dim)
        self.mod = _mlp(2, h, 2 * dim)
        self.gate = nn.Parameter(torch.zeros(()))
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.1)
                nn.init.zeros_(m.bias)
        with torch.no_grad():
            self.mod[-1].bias[:dim] = 1.0  # gamma starts at 1, beta at 0

    def film(self, ego_motion: torch.Tensor, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """(gamma (D,), beta (D,)) for one ego motion."""
        mags = motion_magnitudes(ego_motion).to(device=self.gate.device, dtype=dtype)
        gamma, beta = self.mod(mags).chunk(2, dim=-1)
        return gamma, beta

    def forward(self, q: torch.Tensor, delta: torch.Tensor, ego_motion: torch.Tensor) -> torch.Tensor:
        if q.shape[0] == 0:
            return q
        gamma, beta = self.film(ego_motion, q.dtype)
        update = self.upd(torch.cat([q, self.mot(delta.to(q.dtype))], dim=-1))
        return q + torch.sigmoid(self.gate) * (gamma * update + beta)


EMC_MODES = ("none", "geometric", "feature_aware")


def identity_motion(like: torch.Tensor) -> torch.Tensor:
    """A (4, 4) float64 identity on ``like``'s device (EMC off: the state does not move)."""
    return torch.eye(4, dtype=torch.float64, device=like.device)


__all__ = ["FeatureAwareEMC", "EMC_MODES", "motion_magnitudes", "identity_motion"]
