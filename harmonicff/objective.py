"""The generator's objective: the weighted spectral tracking loss J_FF of the paper (eq. cost_function)."""

from __future__ import annotations

import torch


def feature_weights(harmonics: int, bin_weights: dict[int, float]) -> torch.Tensor:
    """Per-feature weights of J_FF: w_0 on DC, w_k on Re and Im of bin k (default 1)."""
    w = [bin_weights.get(0, 1.0)]
    for k in range(1, harmonics + 1):
        w += [bin_weights.get(k, 1.0)] * 2
    return torch.tensor(w, dtype=torch.float64)


def j_ff(y_ref: torch.Tensor, y: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """J_FF (paper eq. cost_function), averaged over the batch: sum_k w_k |Yr_k - Y_k|^2 / (2 n_f + 1)."""
    return torch.mean(torch.sum(weights.to(y) * (y_ref - y) ** 2, dim=-1) / y.shape[-1])
