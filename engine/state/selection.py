"""Which slots survive a refresh under the budget.

Eligible slots (see :func:`engine.state.confidence.eligible`) are ranked 1..n in
ascending order of a value, ties broken by slot index (a stable sort). With more
than ``budget`` eligible, the policy keeps ``budget`` of them:

- "multinomial": sampling without replacement, probability proportional to the
  hybrid rank r = max(rank(rho), rank(alpha));
- "topk": the ``budget`` largest hybrid ranks (equal ranks: the lower slot index first);
- "opacity": sampling without replacement proportional to rank(alpha);
- "score": sampling without replacement proportional to rank(score).

Sampling is exact: Gumbel-top-k keys log(r) - log(E), E = -log(1 - u) ~ Exp(1) with
one float64 uniform u per slot from the caller's torch.Generator; the keys' order is
that of sequential sampling without replacement. The Taichi kernel scatters both ranks
(from stable sorts of all K slots with the ineligible ones moved last, so nothing is
gathered) and forms the keys in one launch; the sorts and the top-k stay in torch.
"""
import functools

import taichi as ti
import torch

from ._common import check_backend, check_count, check_generator, validate_tensor
from .confidence import eligible as _eligible

POLICIES = ("multinomial", "topk", "opacity", "score")


def ranks(values: torch.Tensor) -> torch.Tensor:
    """Ranks 1..n (int64) of ``values`` (n,) in ascending order, ties by index."""
    order = torch.sort(values, stable=True).indices
    out = torch.empty_like(order)
    out[order] = torch.arange(1, values.shape[0] + 1, device=values.device)
    return out


def _gumbel_keys(weights: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    # key = log w + Gumbel; u in [0, 1) so 1 - u is exact and E = 0 only when u = 0.
    return torch.log(weights.double()) - torch.log(-torch.log(1 - u))


@functools.cache
def _rank_key_kernel(serial: bool):
    i64 = ti.types.ndarray(dtype=ti.i64, ndim=1)
    f64 = ti.types.ndarray(dtype=ti.f64, ndim=1)

    @ti.kernel
    def rank_keys(order_a: i64, order_b: i64, n: ti.i32, elig: ti.types.ndarray(dtype=ti.u8, ndim=1), u: f64,
                  with_keys: ti.i32, rank_a: i64, rank_b: i64, hybrid: i64, keys: f64):
        # order_* sort all K slots with the ineligible ones pushed last, so the first n entries
        # are the eligible slots in stable ascending order: rank = position + 1
        ti.loop_config(serialize=serial)
        for j in range(n):
            rank_a[order_a[j]] = j + 1
        ti.loop_config(serialize=serial)
        for j in range(n):
            rank_b[order_b[j]] = j + 1
        ti.loop_config(serialize=serial)
        for s in range(elig.shape[0]):
            r = ti.cast(-1, ti.i64)
            k = ti.cast(-ti.math.inf, ti.f64)
            if elig[s]:
                r = ti.max(rank_a[s], rank_b[s])
                if with_keys:
                    k = ti.log(ti.cast(r, ti.f64)) - ti.log(-ti.log(1.0 - u[s]))
            hybrid[s] = r
            keys[s] = k

    return rank_keys


def select_from_eligible(eligible: torch.Tensor, rho: torch.Tensor, opacities: torch.Tensor, budget: int,
                         policy: str, generator: torch.Generator, score=None, backend: str = "taichi"):
    """:func:`select_survivors` given the eligibility mask (K,) bool already computed (checks skipped).

    Random numbers: one uniform per slot (K of them, float64), whatever the backend.
    """
    k, device = eligible.shape[0], eligible.device
    n = int(eligible.sum())
    if n <= budget:
        return torch.nonzero(eligible).flatten()
    a, b = {"multinomial": (rho, opacities), "topk": (rho, opacities),
            "opacity": (opacities, opacities), "score": (score, score)}[policy]
    sampled = policy != "topk"
    u = torch.rand(k, generator=generator, dtype=torch.float64, device=device) if sampled else None
    if backend == "torch":
        idx = torch.nonzero(eligible).flatten()
        hybrid = torch.maximum(ranks(a[idx]), ranks(b[idx]))
        if sampled:
            pick = torch.topk(_gumbel_keys(hybrid, u[idx]), budget, sorted=False).indices
        else:
            pick = torch.sort(hybrid, descending=True, stable=True).indices[:budget]
        return torch.sort(idx[pick]).values
    # Taichi: no gathers; sort all K with the ineligible slots moved to the end (values are finite)
    inf = torch.tensor(float("inf"), dtype=a.dtype, device=device)
    order_a = torch.sort(torch.where(eligible, a, inf), stable=True).indices
    order_b = order_a if b is a else torch.sort(torch.where(eligible, b, inf.to(b.dtype)), stable=True).indices
    rank_a, rank_b, hybrid = (torch.empty(k, dtype=torch.int64, device=device) for _ in range(3))
    keys = torch.empty(k, dtype=torch.float64, device=device)
    _rank_key_kernel(device.type == "cpu")(order_a, order_b, n, eligible.view(torch.uint8), u if sampled else keys, int(sampled),
                       rank_a, rank_b, hybrid, keys)
    if sampled:
        pick = torch.topk(keys, budget, sorted=False).indices
    else:  # ineligible slots have hybrid -1; equal ranks keep the lower slot index
        pick = torch.sort(hybrid, descending=True, stable=True).indices[:budget]
    return torch.sort(pick).values


def select_survivors(rho: torch.Tensor, opacities: torch.Tensor, positions: torch.Tensor, region, budget: int,
                     policy: str, generator: torch.Generator, tau_rho: float = 0.01, tau_alpha: float = 0.01,
                     score=None, backend: str = "taichi") -> torch.Tensor:
    """Indices of the slots kept by a refresh.

    Args:
        rho: (K,) confidence. opacities: (K,) alpha. positions: (K, 3) metres.
        region: box a survivor must lie in, lo <= p < hi: None, a VoxelGrid, six numbers
            [x0, y0, z0, x1, y1, z1] or a (2, 3) tensor.
        budget: how many may survive (K - M in a refresh).
        policy: "multinomial", "topk", "opacity" or "score" (see the module docstring).
        generator: torch.Generator on the inputs' device (the only randomness).
        tau_rho, tau_alpha: eligibility thresholds.
        score: (K,) per-slot score, required by the "score" policy.
        backend: "taichi" (ranks and keys in one kernel) or "torch" (the reference).

    Returns:
        int64 (S,) slot indices in ascending order, S = min(budget, number eligible).
    """
    validate_tensor(rho, "rho", (None,))
    k, device = rho.shape[0], rho.device
    validate_tensor(opacities, "opacities", (k,), rho.dtype, device)
    budget = check_count(budget, "budget")
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    if policy == "score":
        if score is None:
            raise ValueError("policy 'score' needs a score tensor (K,)")
        validate_tensor(score, "score", (k,), device=device)
    check_generator(generator, device)
    check_backend(backend, (rho, "rho"))
    elig = _eligible(rho, opacities, positions, region, tau_rho, tau_alpha)
    return select_from_eligible(elig, rho, opacities, budget, policy, generator, score, backend)
