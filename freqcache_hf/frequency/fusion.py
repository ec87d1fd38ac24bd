"""The fusion of Alg. 1: candidates, and the K_final lowest-energy candidates to reuse."""

from __future__ import annotations

import torch


def select_reused(
    candidates: torch.Tensor, energy: torch.Tensor, k_reuse: torch.Tensor, flushed: torch.Tensor
) -> torch.Tensor:
    """Reuse the K_final = min(K_reuse, K_candidate) candidates of lowest energy E.

    Args:
        candidates: ``(B, N)`` bool, aligned and not an edge (and past the token gate, if on).
        energy: ``(B, N)`` high-frequency energy E of each token.
        k_reuse: ``(B,)`` budget K_reuse.
        flushed: ``(B,)`` bool; a flushed pair reuses nothing.

    Returns:
        ``(B, N)`` bool reuse mask. Ties in E are broken by token order (stable sort).
    """
    keyed = torch.where(candidates, energy, torch.full_like(energy, float("inf")))
    order = torch.sort(keyed, dim=1, stable=True).indices
    rank = torch.empty_like(order)
    rank.scatter_(1, order, torch.arange(order.shape[1], device=order.device).expand_as(order))
    k_final = torch.minimum(k_reuse, candidates.sum(dim=1))
    k_final = torch.where(flushed, torch.zeros_like(k_final), k_final)
    return rank < k_final[:, None]
