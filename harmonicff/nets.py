"""Networks: the MLP, a standardiser, the surrogate F: U -> Y, and the generator G with its constraint layer.

Everything works on packed features in SI units [DC, Re1, Im1, ..., ReH, ImH] (spectral.py); the
standardisers inside each module make the MLPs see O(1) numbers.
"""

from __future__ import annotations

import torch
from torch import nn

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "gelu": nn.GELU, "silu": nn.SiLU}


def mlp(n_in: int, n_out: int, hidden: list[int], activation: str) -> nn.Sequential:
    layers: list[nn.Module] = []
    w = n_in
    for h in hidden:
        layers += [nn.Linear(w, h), ACTIVATIONS[activation]()]
        w = h
    layers.append(nn.Linear(w, n_out))
    return nn.Sequential(*layers)


class Standardiser(nn.Module):
    """x -> (x - mean) / std with fixed buffers (std floored so constant features stay finite)."""

    def __init__(self, n: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(n, dtype=torch.float64))
        self.register_buffer("std", torch.ones(n, dtype=torch.float64))

    def fit(self, x: torch.Tensor) -> Standardiser:
        self.mean.copy_(x.mean(dim=0).to(self.mean))
        s = x.std(dim=0).to(self.std)
        self.std.copy_(torch.where(s > 1e-12 * s.max().clamp(min=1e-30), s, torch.ones_like(s)))
        return self

    def forward(self, x):
        return (x - self.mean.to(x)) / self.std.to(x)

    def inverse(self, z):
        return z * self.std.to(z) + self.mean.to(z)


class Surrogate(nn.Module):
    """F: input spectrum U (SI) -> output spectrum Y (SI)."""

    def __init__(self, n_features: int, hidden: list[int], activation: str):
        super().__init__()
        self.x_std = Standardiser(n_features)
        self.y_std = Standardiser(n_features)
        self.net = mlp(n_features, n_features, hidden, activation)

    def forward_standardised(self, u):
        return self.net(self.x_std(u))

    def forward(self, u):
        return self.y_std.inverse(self.forward_standardised(u))


class ConstraintLayer(nn.Module):
    """At most N active input components, always the reference's own; amplitudes inside the envelope.

    - selection: the reference's active bins are kept; the remaining N - n_ref slots go to the other bins
      with the largest amplitude; all others are zeroed. The selection is a hard mask, gradients flow
      through the kept values.
    - envelope: each kept AC component's amplitude is clipped to [0, amp_max[k]] keeping its phase, the DC
      value to [dc_min, dc_max] (the surrogate's training envelope).
    - actuator limit (optional): if the peak |u(t)| over a period exceeds it, the whole signal is scaled
      down to it.
    """

    def __init__(self, harmonics: int, max_components: int, allowed_bins: list[int], amp_max, dc_range,
                 peak_limit: float | None = None, ref_threshold: float = 1e-9):
        super().__init__()
        self.h = harmonics
        self.n = max_components
        allowed = torch.zeros(harmonics + 1, dtype=torch.bool)
        allowed[list(allowed_bins)] = True
        self.register_buffer("allowed", allowed)
        self.register_buffer("amp_max", torch.as_tensor(amp_max, dtype=torch.float64))  # (H+1,), [0] unused
        self.register_buffer("dc_range", torch.as_tensor(dc_range, dtype=torch.float64))
        self.peak_limit = peak_limit
        self.ref_threshold = ref_threshold
        th = torch.linspace(0, 2 * torch.pi, 256 + 1, dtype=torch.float64)[:-1]
        cols = [torch.ones_like(th)]
        for k in range(1, harmonics + 1):
            cols += [torch.cos(k * th), -torch.sin(k * th)]
        self.register_buffer("synth", torch.stack(cols, dim=1))  # (256, F)

    def bin_amplitudes(self, f):
        ac = torch.sqrt(f[..., 1::2] ** 2 + f[..., 2::2] ** 2 + 1e-30)
        return torch.cat([f[..., :1].abs(), ac], dim=-1)

    def selection(self, u, ref):
        """Boolean mask (B, H+1) of the kept bins."""
        ref_on = self.bin_amplitudes(ref) > self.ref_threshold * self.bin_amplitudes(ref).amax(-1, keepdim=True)
        ref_on = ref_on & self.allowed
        score = self.bin_amplitudes(u).detach().clone()
        score = torch.where(self.allowed, score, torch.full_like(score, -1.0))
        score = torch.where(ref_on, torch.full_like(score, float("inf")), score)
        k = min(self.n, int(self.allowed.sum()))
        top = torch.topk(score, k, dim=-1).indices
        keep = torch.zeros_like(ref_on)
        keep.scatter_(-1, top, True)
        keep = keep & (score > -1.0)
        return keep | ref_on

    def forward(self, u, ref):
        keep = self.selection(u, ref)
        fmask = torch.cat([keep[..., :1], keep[..., 1:].repeat_interleave(2, dim=-1)], dim=-1).to(u)
        u = u * fmask
        dc = torch.clamp(u[..., :1], self.dc_range[0].to(u), self.dc_range[1].to(u)) * fmask[..., :1]
        amp = self.bin_amplitudes(u)[..., 1:]
        scale = torch.clamp(self.amp_max[1:].to(u) / amp, max=1.0)
        ac = u[..., 1:] * scale.repeat_interleave(2, dim=-1)
        out = torch.cat([dc, ac], dim=-1)
        if self.peak_limit is not None:
            peak = (out @ self.synth.to(out).T).abs().amax(-1, keepdim=True)
            out = out * torch.clamp(self.peak_limit / peak.clamp(min=1e-30), max=1.0)
        return out


class Generator(nn.Module):
    """G: reference spectrum Yr (SI) -> input spectrum U (SI), ending in the constraint layer."""

    def __init__(self, n_features: int, hidden: list[int], activation: str, constraint: ConstraintLayer):
        super().__init__()
        self.r_std = Standardiser(n_features)
        self.u_std = Standardiser(n_features)
        self.net = mlp(n_features, n_features, hidden, activation)
        self.constraint = constraint

    def raw(self, ref):
        return self.u_std.inverse(self.net(self.r_std(ref)))

    def forward(self, ref, constrained: bool = True):
        u = self.raw(ref)
        return self.constraint(u, ref) if constrained else u
