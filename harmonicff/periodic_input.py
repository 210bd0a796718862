"""Periodic inputs of a batch of trajectories, as the RK4 kernels read them.

RK4 needs the input at t, t + dt/2 and t + dt, so one period of N steps is a table of 2N half-step
values per trajectory. A multisine is given by its packed grid features (DC, Re c_k, Im c_k); a compiled
kernel synthesises it itself from them (`synthesises_input`), every other kernel reads the table.
"""

from __future__ import annotations

import abc
import math

import numpy as np
import torch

from .spectral import synthesis_matrix

# elements of one row block of a table build: 128 k (1 MB of float64) stay in cache through its passes
TABLE_BLOCK_ELEMENTS = 1 << 17


class PeriodicInput(abc.ABC):
    """A batch of periodic inputs, evaluated on the half-step grid of one period."""

    rows: int

    @abc.abstractmethod
    def half_step_table(self, idx: torch.Tensor) -> torch.Tensor:
        """Input values (2N, len(idx)) at t = h dt / 2, h = 0..2N-1, for the selected trajectories."""


class MultisineInput(PeriodicInput):
    """Inputs given by packed grid features (S, 2H+1): u = B(t) @ features."""

    def __init__(self, features, harmonics: int, steps_per_period: int, dtype, device):
        self.features = torch.as_tensor(np.asarray(features), dtype=dtype, device=device)
        self.rows = self.features.shape[0]
        th = 2 * math.pi * np.arange(2 * steps_per_period) / (2 * steps_per_period)
        self.basis = torch.as_tensor(synthesis_matrix(harmonics, th), dtype=dtype, device=device)
        # (2N+1, F): the half-step basis with t = T0 appended, what a compiled kernel synthesises u from
        self.basis_closed = torch.cat([self.basis, self.basis[:1]]).contiguous()

    def half_step_table(self, idx):
        # elementwise sum, not a matmul: each trajectory's table is then bitwise independent of the
        # batch it is computed in (BLAS kernels may block differently for different batch shapes). In
        # blocks of rows that stay in cache through the F passes; over a whole (2N, B) table every pass
        # would stream it through memory (docs/results/bench.md, "Table build").
        f = self.features[idx].T.contiguous()  # (F, B): each feature a contiguous row
        out = torch.empty(self.basis.shape[0], f.shape[1], dtype=f.dtype, device=f.device)
        step = max(1, TABLE_BLOCK_ELEMENTS // max(1, f.shape[1]))
        for lo in range(0, out.shape[0], step):
            basis, block = self.basis[lo : lo + step], out[lo : lo + step]
            torch.mul(basis[:, :1], f[0], out=block)
            term = torch.empty_like(block)
            for j in range(1, f.shape[0]):
                block.add_(torch.mul(basis[:, j : j + 1], f[j], out=term))
        return out


class SampledInput(PeriodicInput):
    """Inputs given directly as half-step samples (S, 2N) of one period (e.g. the full analytic c(v))."""

    def __init__(self, table, dtype, device):
        self.table = torch.as_tensor(np.asarray(table), dtype=dtype, device=device)
        self.rows = self.table.shape[0]

    def half_step_table(self, idx):
        return self.table[idx].T


def synthesises_input(inp: PeriodicInput, backend: str) -> bool:
    """Whether the kernel for `backend` computes `inp` itself from its features (a compiled kernel and a
    multisine) rather than reading a (2N, B) half-step table."""
    return backend == "compile" and isinstance(inp, MultisineInput)
