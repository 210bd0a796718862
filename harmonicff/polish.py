"""Polish G's input through the frozen surrogate: choose the component set and its coefficients by J_FF.

For every candidate set of input bins (the reference's own plus any N - n_ref others), a damped
Gauss-Newton (Levenberg-Marquardt) iteration on the coefficients of that set minimises the weighted
J_FF between the reference and F(u), starting from G's output masked to the set, with amplitudes
projected into the surrogate's training envelope, and under the actuator's peak limit where the
generator has one, after every step. The set with the lowest J_FF wins.
This uses only the learned surrogate, never the plant: it is the data-driven counterpart of solving
the regulator equations numerically, with G's answer as the starting point.

Everything is batched over (reference x candidate set) with torch.func (vmap of jacrev).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import torch
from torch.func import jacrev, vmap

from .nets import ConstraintLayer, GeneratorNet, Surrogate


def candidate_sets(ref_bins: set[int], allowed: list[int], n: int) -> list[tuple[int, ...]]:
    """Every set of max(n, |ref|) allowed bins that contains the reference's bins."""
    ref = sorted(ref_bins & set(allowed))
    others = [k for k in allowed if k not in ref]
    extra = max(0, n - len(ref))
    extra = min(extra, len(others))
    return [tuple(sorted(ref + list(c))) for c in itertools.combinations(others, extra)]


def feature_mask(bins: tuple[int, ...], harmonics: int) -> torch.Tensor:
    """Boolean mask (2H+1,) of the packed features of the given bins."""
    m = torch.zeros(2 * harmonics + 1, dtype=torch.bool)
    for k in bins:
        if k == 0:
            m[0] = True
        else:
            m[2 * k - 1] = m[2 * k] = True
    return m


@dataclass
class Candidates:
    """Every candidate set of every reference, polished: row c is reference `rows[c]` on `sets[c]`."""

    refs: int  # how many references [-]
    rows: list[int]
    sets: list[tuple[int, ...]]
    u: np.ndarray  # (C, F) polished inputs, zero off their set [input unit, packed]
    j_ff: np.ndarray  # (C,) J_FF through the surrogate [display unit^2]

    def best(self) -> tuple[np.ndarray, np.ndarray, list[tuple[int, ...]]]:
        """Each reference's lowest-J_FF candidate: (U (R, F), J_FF (R,) [display unit^2], its bin sets)."""
        best_u = np.zeros((self.refs, self.u.shape[1]))
        best_j = np.full(self.refs, np.inf)
        best_s: list[tuple[int, ...]] = [()] * self.refs
        rows, j = np.asarray(self.rows, dtype=np.int64), self._sortable_j_ff()
        order = np.lexsort((j, rows))  # by reference, then J_FF; stable, so a tie keeps the first set
        first = order[np.r_[True, rows[order][1:] != rows[order][:-1]]] if len(order) else order
        for c in first[j[first] < np.inf]:  # a reference whose every set diverged keeps no input (J_FF inf)
            i = int(rows[c])
            best_u[i], best_j[i], best_s[i] = self.u[c], self.j_ff[c], self.sets[c]
        return best_u, best_j, best_s

    def ranked(self, i: int) -> list[int]:
        """Reference i's candidate rows, lowest J_FF first (ties keep the order of `candidate_sets`)."""
        j = self._sortable_j_ff()
        return sorted((c for c, r in enumerate(self.rows) if r == i), key=lambda c: float(j[c]))

    def _sortable_j_ff(self) -> np.ndarray:
        """J_FF with a diverged candidate's NaN read as inf, so that it sorts last."""
        j = np.asarray(self.j_ff, dtype=np.float64)
        return np.where(np.isnan(j), np.inf, j)


def polish(
    surrogate: Surrogate,
    generator: GeneratorNet,
    refs: np.ndarray,
    weights: torch.Tensor,
    display_scale: float,
    iterations: int = 25,
) -> Candidates:
    """Every candidate set of every reference (`candidate_sets`), its coefficients polished through F;
    `.best()` is each reference's input, J_FF and set.

    Parameters
    ----------
    surrogate : the frozen F
    generator : G, whose answer (masked to each set) is the starting point and whose constraint layer
        gives the allowed bins, the component count and the envelope
    refs : (R, F) references' features [output unit, packed]
    weights : (F,) J_FF's feature weights [-]
    display_scale : output unit -> display unit [-]
    iterations : Levenberg-Marquardt iterations [-]
    """
    layer: ConstraintLayer = generator.constraint
    h = layer.h
    allowed = [k for k in range(h + 1) if bool(layer.allowed[k])]
    r = torch.as_tensor(refs, dtype=torch.float64)
    with torch.no_grad():
        u_free = generator(r, select=False)
        ref_on = layer.reference_bins(r)
    w = weights.to(torch.float64)
    sw = torch.sqrt(w) * display_scale / np.sqrt(2 * h + 1)
    rows, masks, sets = [], [], []
    for i in range(len(refs)):
        rb = {k for k in range(h + 1) if bool(ref_on[i, k])}
        for s in candidate_sets(rb, allowed, layer.n):
            rows.append(i)
            masks.append(feature_mask(s, h))
            sets.append(s)
    idx = torch.as_tensor(rows)
    mask = torch.stack(masks).to(torch.float64)  # (C, F)
    target = r[idx]
    u = layer.project(u_free[idx] * mask)

    def residual(u1, m1, t1):
        return sw * (surrogate(layer.project((u1 * m1)[None, :]))[0] - t1)

    jac = vmap(jacrev(residual), in_dims=(0, 0, 0))
    res = vmap(residual, in_dims=(0, 0, 0))
    lam = torch.full((len(idx),), 1e-2, dtype=torch.float64)
    with torch.no_grad():
        cost = (res(u, mask, target) ** 2).sum(-1)
    eye = torch.eye(u.shape[1], dtype=torch.float64)
    for _ in range(iterations):
        J = jac(u, mask, target) * mask[:, None, :]  # (C, F_out, F_in), only the set's coefficients move
        e = res(u, mask, target)
        JtJ = J.transpose(1, 2) @ J
        g = (J.transpose(1, 2) @ e[..., None])[..., 0]
        diag = torch.diagonal(JtJ, dim1=1, dim2=2)
        A = JtJ + lam[:, None, None] * (torch.diag_embed(diag) + 1e-12 * eye) + (1 - mask)[:, :, None] * eye
        step = -torch.linalg.solve(A, g[..., None])[..., 0] * mask
        with torch.no_grad():
            trial = layer.project(u + step)
            c_new = (res(trial, mask, target) ** 2).sum(-1)
        better = c_new < cost
        u = torch.where(better[:, None], trial, u)
        cost = torch.where(better, c_new, cost)
        lam = torch.where(better, lam * 0.3, lam * 10.0).clamp(1e-9, 1e9)
    return Candidates(len(refs), rows, sets, (u * mask).detach().numpy(), cost.detach().numpy().astype(np.float64))
