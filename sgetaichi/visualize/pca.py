"""RGB colours from a PCA of query features, fitted once so that colours compare across frames.

:class:`FeaturePCA` is fitted on the features of every frame shown (stacked), then maps
any feature to a colour: the first three principal components, each scaled to [0, 1]
by the 2nd and 98th percentiles of the fitted data and clipped. By default each feature is
first divided by its L2 norm (``normalize``): the colours show the features' directions, not
their magnitudes (the streaming state's carried features grow in norm from frame to frame,
which would otherwise be all the first component shows). The fit is
deterministic: the components come from an SVD of the centred data and each one's
sign is fixed so that its largest-magnitude loading is positive. The same feature gets
the same colour in every frame.
"""
from __future__ import annotations

import numpy as np


class FeaturePCA:
    """``FeaturePCA().fit([feats_frame0, feats_frame1, ...])``, then ``colors(feats)`` -> (N, 3) in [0, 1].

    Attributes after :meth:`fit`: ``mean`` (D,), ``components`` (3, D) orthonormal rows
    (fewer than 3 when D or the sample count is smaller, the missing channels then mid-grey),
    ``lo`` / ``hi`` (3,) the percentile range each component is scaled by.
    """

    def __init__(self, n_components: int = 3, percentiles=(2.0, 98.0), normalize: bool = True,
                 max_samples: int = 200_000):
        self.n_components, self.percentiles, self.max_samples = int(n_components), percentiles, int(max_samples)
        self.normalize = bool(normalize)
        self.mean = self.components = self.lo = self.hi = None

    def fit(self, features) -> "FeaturePCA":
        """Fit on (N, D) features, or a list of per-frame (N_t, D) arrays (stacked)."""
        x = self._prepare(_stack(features))
        if len(x) > self.max_samples:    # an even, deterministic thinning
            x = x[np.linspace(0, len(x) - 1, self.max_samples).astype(np.int64)]
        self.mean = x.mean(axis=0)
        xc = x - self.mean
        _, _, vt = np.linalg.svd(xc, full_matrices=False)
        comps = vt[: self.n_components]
        pivot = np.argmax(np.abs(comps), axis=1)
        comps = comps * np.sign(comps[np.arange(len(comps)), pivot])[:, None]
        self.components = comps
        proj = xc @ comps.T
        self.lo, self.hi = (np.percentile(proj, p, axis=0) for p in self.percentiles)
        return self

    def transform(self, features) -> np.ndarray:
        """(N, D) -> (N, k) principal-component coordinates."""
        if self.components is None:
            raise RuntimeError("FeaturePCA.transform before fit")
        return (self._prepare(np.asarray(features, np.float64)) - self.mean) @ self.components.T

    def _prepare(self, x: np.ndarray) -> np.ndarray:
        if not self.normalize:
            return x
        return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)

    def colors(self, features) -> np.ndarray:
        """(N, D) -> (N, 3) float RGB in [0, 1] (components 1, 2, 3 -> red, green, blue)."""
        p = self.transform(features)
        span = np.where(self.hi - self.lo > 1e-12, self.hi - self.lo, 1.0)
        rgb = np.full((p.shape[0], 3), 0.5)
        rgb[:, : p.shape[1]] = np.clip((p - self.lo) / span, 0.0, 1.0)
        return rgb


def _stack(features) -> np.ndarray:
    if isinstance(features, (list, tuple)):
        if not features:
            raise ValueError("FeaturePCA.fit: no features")
        x = np.concatenate([np.asarray(f, np.float64).reshape(len(f), -1) for f in features])
    else:
        x = np.asarray(features, np.float64)
    if x.ndim != 2 or len(x) < 2:
        raise ValueError(f"FeaturePCA.fit needs (N >= 2, D) features, got shape {x.shape}")
    return x


__all__ = ["FeaturePCA"]
