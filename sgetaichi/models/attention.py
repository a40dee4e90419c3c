"""Attention building blocks: multi-head attention, serialised window attention, FFN, deformable sampling."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class MultiHeadAttention(nn.Module):
    """``forward(q (B, Lq, D), k (B, Lk, D), v (B, Lk, D), mask=None) -> (B, Lq, D)``.

    ``mask`` is a bool (B, Lk) key-padding mask (True = ignore). Leading batch
    dims may be more than one (windows are batched this way).
    """

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"attention dim {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.o = nn.Linear(dim, dim)

    def _split(self, x):
        return x.reshape(x.shape[0], x.shape[1], self.heads, -1).transpose(1, 2)

    def forward(self, q, k, v, mask=None, attn_mask=None):
        """``attn_mask``: optional bool (..., Lq, Lk) (True = may attend), broadcast over the
        leading dims of ``q``; every query must be allowed at least one key."""
        # leading dims are folded into one batch dim: the fused CPU/GPU kernels take 4-D inputs
        lead = q.shape[:-2]
        q, k, v = q.reshape(-1, *q.shape[-2:]), k.reshape(-1, *k.shape[-2:]), v.reshape(-1, *v.shape[-2:])
        qh, kh, vh = self._split(self.q(q)), self._split(self.k(k)), self._split(self.v(v))
        if attn_mask is not None:
            am = attn_mask.expand(*lead, *attn_mask.shape[-2:]).reshape(-1, 1, *attn_mask.shape[-2:])
            if mask is not None:
                am = am & ~mask.reshape(-1, mask.shape[-1])[:, None, None, :]
            attn_mask = am
        elif mask is not None:
            attn_mask = ~mask.reshape(-1, mask.shape[-1])[:, None, None, :]
        out = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=attn_mask)
        out = self.o(out.transpose(1, 2).flatten(-2))
        return out.reshape(*lead, *out.shape[-2:])


class FFN(nn.Module):
    def __init__(self, dim: int, ratio: float = 4.0):
        super().__init__()
        hidden = int(dim * ratio)
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x):
        return self.net(x)


class PreNorm(nn.Module):
    """Residual ``x + f(norm(x), ...)``."""

    def __init__(self, dim: int, fn: nn.Module):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.fn = fn

    def forward(self, x, *args, **kwargs):
        return x + self.fn(self.norm(x), *args, **kwargs)


def window_attention(attn: MultiHeadAttention, x: torch.Tensor, order: torch.Tensor, window: int,
                     pos: torch.Tensor | None = None) -> torch.Tensor:
    """Self-attention within consecutive windows of a serialised order.

    Args:
        x: (B, K, D) tokens; order: (B, K) serialised permutation (from ``serialize``).
        window: tokens per window. When ``window`` does not divide K, the last window is
            the last ``window`` tokens (it overlaps the one before; the overlapped tokens
            keep the earlier window's output), so no padding or mask is needed and the
            fused attention kernels apply.
        pos: optional (B, K, D) position encoding added to queries and keys.
    Returns:
        (B, K, D) in the original token order.
    """
    b, k, d = x.shape
    w = min(window, k)
    n_win = -(-k // w)
    starts = torch.clamp(torch.arange(n_win, device=x.device) * w, max=k - w)
    slots = (starts[:, None] + torch.arange(w, device=x.device)).reshape(-1)  # (n_win * w,) serial positions
    tok = order[:, slots]  # (B, n_win * w) token indices
    idx = tok[..., None].expand(-1, -1, d)
    xs = x.gather(1, idx)
    qk = xs if pos is None else xs + pos.gather(1, idx)
    out = attn(qk.reshape(b, n_win, w, d), qk.reshape(b, n_win, w, d), xs.reshape(b, n_win, w, d))
    out = out.reshape(b, n_win * w, d)
    # each serial position is owned by the first window that holds it
    owner = torch.ones(n_win * w, dtype=torch.bool, device=x.device)
    if n_win * w > k:
        tail = torch.arange(w, device=x.device) + starts[-1]
        owner[(n_win - 1) * w:] = tail >= (n_win - 1) * w
    keep = torch.nonzero(owner).squeeze(1)
    return out.new_empty(b, k, d).scatter_(1, idx[:, keep], out[:, keep])


def sliding_window_attention(attn: MultiHeadAttention, x: torch.Tensor, order: torch.Tensor, window: int,
                             pos: torch.Tensor | None = None) -> torch.Tensor:
    """Self-attention over a serialised order where token i attends to the tokens j with
    |rank(i) - rank(j)| <= window // 2 (a band around each token, no block edges).

    Computed blockwise: the serial sequence is cut into blocks of ``window // 2`` and
    each block attends to itself and its two neighbours under the band mask, so the
    cost is linear in K. Same arguments and result layout as :func:`window_attention`.
    """
    b, k, d = x.shape
    half = window // 2
    idx = order[..., None].expand(-1, -1, d)
    xs = x.gather(1, idx)
    qk = xs if pos is None else xs + pos.gather(1, idx)
    if half >= k - 1:  # the band covers everything: plain attention
        out = attn(qk, qk, xs)
        return out.new_empty(b, k, d).scatter_(1, idx, out)
    blk = max(half, 1)
    n_blk = -(-k // blk)
    padded = n_blk * blk
    pad = padded - k + 2 * blk  # a block of padding on each side, plus the tail
    qk_p = F.pad(qk, (0, 0, blk, pad - blk))
    xs_p = F.pad(xs, (0, 0, blk, pad - blk))
    # keys of block n: serial positions [(n - 1) * blk, (n + 2) * blk) (shifted by the front padding)
    key_pos = (torch.arange(n_blk, device=x.device)[:, None] * blk + torch.arange(3 * blk, device=x.device))
    q_pos = torch.arange(n_blk, device=x.device)[:, None] * blk + torch.arange(blk, device=x.device)  # (n, blk)
    kq = qk_p[:, key_pos]  # (B, n, 3 blk, D)
    kv = xs_p[:, key_pos]
    qq = qk_p[:, q_pos + blk]  # (B, n, blk, D)
    rel = (key_pos - blk)[:, None, :] - q_pos[:, :, None]  # (n, blk, 3 blk) serial j - i
    real = (key_pos - blk >= 0) & (key_pos - blk < k)
    band = (rel.abs() <= half) & real[:, None, :]
    out = attn(qq, kq, kv, attn_mask=band[None].expand(b, -1, -1, -1))  # (B, n, blk, D)
    out = out.reshape(b, padded, d)[:, :k]
    return out.new_empty(b, k, d).scatter_(1, idx, out)


class DeformableSampler(nn.Module):
    """Learned sampling points around each query and softmax weights over them.

    ``points(query (B, K, D), centre (B, K, 3) metres) -> (B, K, P, 3)`` metres;
    ``combine(samples (B, K, P, C), query) -> (B, K, D)``.
    """

    def __init__(self, dim: int, num_points: int, radius_m: float, value_dim: int | None = None):
        super().__init__()
        self.num_points, self.radius = num_points, radius_m
        self.offsets = nn.Linear(dim, num_points * 3)
        self.weights = nn.Linear(dim, num_points)
        self.proj = nn.Linear(value_dim or dim, dim)
        nn.init.zeros_(self.offsets.weight)
        with torch.no_grad():  # start from points spread on a sphere
            g = torch.Generator().manual_seed(0)
            init = torch.randn(num_points, 3, generator=g)
            init = init / init.norm(dim=-1, keepdim=True) * 0.5
            self.offsets.bias.copy_(init.flatten())

    def points(self, query, centre):
        off = torch.tanh(self.offsets(query)).reshape(*query.shape[:-1], self.num_points, 3) * self.radius
        return centre[..., None, :] + off

    def combine(self, samples, query):
        w = self.weights(query).softmax(dim=-1)
        return self.proj((samples * w[..., None]).sum(dim=-2))
