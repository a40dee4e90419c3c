"""Which slots survive a refresh under the budget.

Eligible slots (see :func:`engine.state.confidence.eligible`) are ranked 1..n in
ascending order of a value, ties broken by slot index (a stable sort). With more
than ``budget`` eligible, the policy keeps ``budget`` of them:

- "multinomial" (the paper's M(r), default): sampling without replacement, probability
  proportional to the hybrid rank r = max(rank(rho), rank(alpha));
- "topk" (top-k(r)): the ``budget`` largest hybrid ranks (equal ranks: the lower slot index first);
- "opacity" (M(alpha)): sampling without replacement proportional to rank(alpha);
- "multinomial_acc" (M(r_acc)): proportional to r_acc = max(rank(acc), rank(alpha)), where
  acc is the caller's per-slot ``score`` (an accuracy head's prediction);
- "score": sampling without replacement proportional to rank(score).

Sampling is exact: Gumbel-top-k keys log(r) - log(E), E = -log(1 - u) ~ Exp(1) with
one float64 uniform u per slot from the caller's torch.Generator; the keys' order is
that of sequential sampling without replacement. The Taichi path sorts both value rows
in one stable torch sort over all K slots with the ineligible ones moved last (so
nothing is gathered), scatters the ranks and forms the keys in one kernel, takes
torch.topk of the keys and returns the picked slots ascending through a mask (no
second sort). "topk" uses the integer key hybrid * K + (K - 1 - slot), unique, so
torch.topk is exact there too.
"""
import functools

import taichi as ti
import torch

from ._common import check_backend, check_count, check_generator, validate_tensor
from .confidence import eligible as _eligible

POLICIES = ("multinomial", "topk", "opacity", "multinomial_acc", "score")
SCORED = ("multinomial_acc", "score")  # policies that read the per-slot score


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
                  sampled: ti.i32, rank_a: i64, rank_b: i64, keys: f64):
        # order_* sort all K slots with the ineligible ones pushed last, so the first n entries
        # are the eligible slots in stable ascending order: rank = position + 1
        ti.loop_config(serialize=serial)
        for j in range(n):
            rank_a[order_a[j]] = j + 1
            rank_b[order_b[j]] = j + 1
        ti.loop_config(serialize=serial)
        for s in range(elig.shape[0]):
            key = ti.cast(-ti.math.inf, ti.f64)
            if elig[s]:
                r = ti.max(rank_a[s], rank_b[s])
                if sampled:
                    key = ti.log(ti.cast(r, ti.f64)) - ti.log(-ti.log(1.0 - u[s]))
                else:  # unique integers (exact in float64 below 2**53): larger rank, then lower slot
                    key = ti.cast(r * elig.shape[0] + (elig.shape[0] - 1 - s), ti.f64)
            keys[s] = key

    return rank_keys


def _policy_values(policy, rho, opacities, score):
    return {"multinomial": (rho, opacities), "topk": (rho, opacities), "opacity": (opacities, opacities),
            "multinomial_acc": (score, opacities), "score": (score, score)}[policy]


def select_from_eligible(eligible: torch.Tensor, rho: torch.Tensor, opacities: torch.Tensor, budget: int,
                         policy: str, generator: torch.Generator, score=None, backend: str = "taichi"):
    """:func:`select_survivors` given the eligibility mask (K,) bool already computed (checks skipped).

    Random numbers: one float64 uniform per slot (K of them) for the sampled policies (also
    when at most ``budget`` slots are eligible and all are kept), none for "topk", whatever
    the backend.
    """
    k, device = eligible.shape[0], eligible.device
    sampled = policy != "topk"
    # drawn whether or not they are needed, so every path (and the fused CPU refresh, which
    # knows the number eligible only inside its kernel) consumes the same random numbers
    u = torch.rand(k, generator=generator, dtype=torch.float64, device=device) if sampled else None
    n = int(eligible.sum())
    if n <= budget:
        return torch.nonzero(eligible).flatten()
    if score is not None:  # ranked in the state's dtype by both backends
        score = score.to(rho.dtype)
    a, b = _policy_values(policy, rho, opacities, score)
    if backend == "torch":
        idx = torch.nonzero(eligible).flatten()
        hybrid = torch.maximum(ranks(a[idx]), ranks(b[idx]))
        if sampled:
            pick = torch.topk(_gumbel_keys(hybrid, u[idx]), budget, sorted=False).indices
        else:
            pick = torch.sort(hybrid, descending=True, stable=True).indices[:budget]
        return torch.sort(idx[pick]).values
    # Taichi: no gathers; sort all K with the ineligible slots moved to the end (values are finite)
    rows = a[None] if b is a else torch.stack([a, b])
    order = torch.sort(torch.where(eligible, rows, torch.full_like(rows[:1], float("inf"))), dim=1, stable=True).indices
    rank_a, rank_b = torch.empty(k, dtype=torch.int64, device=device), torch.empty(k, dtype=torch.int64, device=device)
    keys = torch.empty(k, dtype=torch.float64, device=device)
    _rank_key_kernel(device.type == "cpu")(order[0], order[-1], n, eligible.view(torch.uint8),
                                            u if sampled else keys, int(sampled), rank_a, rank_b, keys)
    pick = torch.topk(keys, budget, sorted=False).indices
    mask = torch.zeros(k, dtype=torch.bool, device=device)
    mask[pick] = True  # back to ascending slot order without a sort
    return torch.nonzero(mask).flatten()


def check_score(score, policy: str, k: int, device) -> None:
    """The per-slot score a scored policy needs: (K,) finite, on the state's device."""
    if policy in SCORED:
        if score is None:
            raise ValueError(f"policy {policy!r} needs a score tensor (K,) = ({k},)")
        validate_tensor(score, "score", (k,), device=device)


def select_survivors(rho: torch.Tensor, opacities: torch.Tensor, positions: torch.Tensor, region, budget: int,
                     policy: str, generator: torch.Generator, tau_rho: float = 0.01, tau_alpha: float = 0.01,
                     score=None, backend: str = "taichi") -> torch.Tensor:
    """Indices of the slots kept by a refresh.

    Args:
        rho: (K,) confidence. opacities: (K,) alpha. positions: (K, 3) metres.
        region: box a survivor must lie in, lo <= p < hi: None, a VoxelGrid, six numbers
            [x0, y0, z0, x1, y1, z1] or a (2, 3) tensor.
        budget: how many may survive (K - M in a refresh).
        policy: one of :data:`POLICIES` (see the module docstring).
        generator: torch.Generator on the inputs' device (the only randomness).
        tau_rho, tau_alpha: eligibility thresholds (rho >= tau_rho or alpha >= tau_alpha, inside ``region``).
        score: (K,) per-slot score (acc), required by "multinomial_acc" and "score".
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
    check_score(score, policy, k, device)
    check_generator(generator, device)
    check_backend(backend, (rho, "rho"))
    elig = _eligible(rho, opacities, positions, region, tau_rho, tau_alpha)
    return select_from_eligible(elig, rho, opacities, budget, policy, generator, score, backend)
