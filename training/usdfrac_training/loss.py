"""The permutation-invariant pairwise loss of Kim, Park, Lee (SIGGRAPH Asia 2024).

With P (n, K) the per-piece group probabilities, S = P Pᵀ the probability that two pieces share a group, and A the
ground-truth same-group matrix:

    L = Σ_ij [ −A_ij log S_ij − (1 − A_ij) log(1 − S_ij) + α S_ij ],   α = 0.1

Relabelling the ground truth leaves A unchanged and permuting the output slots leaves S unchanged, so L needs no
matching. Everything is matrix products: S = P Pᵀ; 1 − S = P (1 − P)ᵀ, a sum of non-negative terms, so it does not
cancel when S → 1 (rows of P sum to 1); Σ_ij S_ij = ‖Pᵀ 1‖². Logs are clamped at `eps`.
"""
from __future__ import annotations

import torch

ALPHA = 0.1


def same_group(labels: torch.Tensor) -> torch.Tensor:
    """(n, n) float: A_ij = 1 where pieces i and j carry the same label; labels (n,) int."""
    return (labels[:, None] == labels[None, :]).to(torch.float32)


def pairwise_loss(probs: torch.Tensor, labels: torch.Tensor, *, alpha: float = ALPHA,
                  eps: float = 1e-7) -> torch.Tensor:
    """Scalar loss of one cloud, divided by n² so clouds of different sizes weigh alike (same optimum as the sum).

    probs (n, K) rows on the simplex (masked slots hold 0); labels (n,) ground-truth groups.
    """
    n = probs.shape[0]
    a = same_group(labels).to(probs.dtype)  # (n, n)
    s = probs @ probs.T  # (n, n)
    s_not = probs @ (1.0 - probs).T  # (n, n) = 1 − S without cancellation
    bce = -(a * torch.log(s.clamp_min(eps)) + (1.0 - a) * torch.log(s_not.clamp_min(eps)))  # (n, n)
    column = probs.sum(dim=0)  # (K,)
    return (bce.sum() + alpha * (column @ column)) / (n * n)


def cloud_losses(logits: torch.Tensor, labels: torch.Tensor, batch: torch.Tensor, n_clouds: int, *,
                 alpha: float = ALPHA) -> torch.Tensor:
    """(B,) `pairwise_loss` of each cloud of a packed batch: logits (n, K_max) (-inf where masked), labels (n,),
    batch (n,) cloud index of each point."""
    probs = logits.softmax(dim=1)  # (n, K_max)
    return torch.stack([pairwise_loss(probs[batch == b], labels[batch == b], alpha=alpha) for b in range(n_clouds)])


def batch_loss(logits: torch.Tensor, labels: torch.Tensor, batch: torch.Tensor, n_clouds: int, *,
               alpha: float = ALPHA) -> torch.Tensor:
    """Mean of `pairwise_loss` over the clouds of a packed batch (see `cloud_losses`)."""
    return cloud_losses(logits, labels, batch, n_clouds, alpha=alpha).mean()
