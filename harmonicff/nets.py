"""Networks: the MLP, a standardiser, the surrogate F: U -> Y, and the generator G with its constraint layer.

Everything works on packed features in SI units [DC, Re1, Im1, ..., ReH, ImH] (spectral.py); the
standardisers inside each module make the MLPs see O(1) numbers.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .spectral import bin_amplitudes, limit_swing, sampled_peak_margin, synthesis_matrix

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "gelu": nn.GELU, "silu": nn.SiLU}


def mlp(n_in: int, n_out: int, hidden: list[int], activation: str) -> nn.Sequential:
    """A multilayer perceptron n_in -> hidden... -> n_out with the named activation between layers."""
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


def rotate(features: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """Time shift by theta / w0: c_k -> c_k exp(j k theta); DC unchanged. theta: (B,) rad of the fundamental."""
    h = (features.shape[-1] - 1) // 2
    k = torch.arange(1, h + 1, dtype=features.dtype, device=features.device)
    ang = theta[:, None] * k[None, :]
    c, s = torch.cos(ang), torch.sin(ang)
    re, im = features[..., 1::2], features[..., 2::2]
    out = torch.empty_like(features)
    out[..., 0] = features[..., 0]
    out[..., 1::2] = re * c - im * s
    out[..., 2::2] = re * s + im * c
    return out


class BestLinearApproximation(nn.Module):
    """The best linear time-invariant approximation of a plant on data: y0 = a + b u0, Y_k = G_k U_k.

    Fitted by least squares per harmonic (complex G_k), it is what classical system identification calls
    the BLA; the networks learn only what it leaves over.
    """

    def __init__(self, harmonics: int):
        super().__init__()
        self.register_buffer("dc", torch.tensor([0.0, 1.0], dtype=torch.float64))  # a, b
        self.register_buffer("gain", torch.zeros(harmonics, 2, dtype=torch.float64))  # Re G_k, Im G_k

    def fit(self, u: torch.Tensor, y: torch.Tensor) -> BestLinearApproximation:
        u, y = u.double(), y.double()
        # the straight line in closed form, not through LAPACK's least squares: MKL's gels gives other last
        # bits on its first call in a process than on later ones, and the same data must give the same
        # model, bit for bit
        u0, y0 = u[:, 0], y[:, 0]
        du = u0 - u0.mean()
        if float(u0.std()) < 1e-12:  # no DC excitation: offset only
            slope = torch.zeros((), dtype=torch.float64)
        else:
            slope = (du * (y0 - y0.mean())).sum() / (du * du).sum()
        self.dc.copy_(torch.stack([y0.mean() - slope * u0.mean(), slope]))
        uc = torch.complex(u[:, 1::2], u[:, 2::2])
        yc = torch.complex(y[:, 1::2], y[:, 2::2])
        den = (uc.abs() ** 2).sum(0)
        g = (yc * uc.conj()).sum(0) / torch.where(den > 0, den, torch.ones_like(den))
        self.gain.copy_(torch.stack([g.real, g.imag], dim=1))
        return self

    def forward(self, u):
        a, b = self.dc.to(u)
        gr, gi = self.gain[:, 0].to(u), self.gain[:, 1].to(u)
        re, im = u[..., 1::2], u[..., 2::2]
        out = torch.empty_like(u)
        out[..., 0] = a + b * u[..., 0]
        out[..., 1::2] = gr * re - gi * im
        out[..., 2::2] = gr * im + gi * re
        return out

    def inverse(self, y):
        """u with forward(u) = y (bins with zero gain get zero input)."""
        a, b = self.dc.to(y)
        gr, gi = self.gain[:, 0].to(y), self.gain[:, 1].to(y)
        mag2 = gr**2 + gi**2
        ir = torch.where(mag2 > 0, gr / mag2.clamp(min=1e-300), torch.zeros_like(gr))
        ii = torch.where(mag2 > 0, -gi / mag2.clamp(min=1e-300), torch.zeros_like(gi))
        re, im = y[..., 1::2], y[..., 2::2]
        out = torch.empty_like(y)
        out[..., 0] = torch.where(
            b != 0, (y[..., 0] - a) / torch.where(b != 0, b, torch.ones_like(b)), torch.zeros_like(y[..., 0])
        )
        out[..., 1::2] = ir * re - ii * im
        out[..., 2::2] = ir * im + ii * re
        return out


def rotation_invariant_scale(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std per feature that commute with time shifts: AC mean 0, Re/Im of a bin share one std."""
    h = (x.shape[1] - 1) // 2
    mean = torch.zeros(x.shape[1], dtype=torch.float64)
    mean[0] = x[:, 0].mean()
    std = torch.empty(x.shape[1], dtype=torch.float64)
    std[0] = x[:, 0].std()
    ac = torch.sqrt(0.5 * (x[:, 1::2] ** 2 + x[:, 2::2] ** 2).mean(0))
    std[1::2] = ac
    std[2::2] = ac
    floor = 1e-12 * float(std.max().clamp(min=1e-30))
    std = torch.where(std > floor, std, torch.ones_like(std))
    del h
    return mean, std


class Surrogate(nn.Module):
    """F: input spectrum U (SI) -> output spectrum Y (SI) = BLA(U) + MLP residual.

    The residual is scaled by one common factor (so the training loss is the plain MSE of Y) and the
    inputs by rotation-invariant scales (so time-shift augmentation sees a consistent standardisation).
    With `members` > 1 it is an ensemble: `net` and the MLPs in `extra`, trained apart, share the BLA
    and the scales, and the residual is their mean.
    """

    def __init__(self, n_features: int, hidden: list[int], activation: str, members: int = 1):
        super().__init__()
        self.bla = BestLinearApproximation((n_features - 1) // 2)
        self.x_std = Standardiser(n_features)
        self.y_std = Standardiser(n_features)
        self.net = mlp(n_features, n_features, hidden, activation)
        self.extra = nn.ModuleList(mlp(n_features, n_features, hidden, activation) for _ in range(members - 1))

    @property
    def members(self) -> int:
        """How many residual MLPs F averages [-]."""
        return 1 + len(self.extra)

    def fit_scales(self, u: torch.Tensor, y: torch.Tensor, linear: bool = True) -> None:
        if linear:
            self.bla.fit(u, y)
        else:
            self.bla.dc.copy_(torch.tensor([0.0, 0.0]))
        m, s = rotation_invariant_scale(u.double())
        self.x_std.mean.copy_(m)
        self.x_std.std.copy_(s)
        r = y.double() - self.bla(u.double())
        self.y_std.mean.zero_()
        self.y_std.mean[0] = r[:, 0].mean()
        self.y_std.std.fill_(float(torch.sqrt(((r - self.y_std.mean) ** 2).mean()).clamp(min=1e-30)))

    def residual_target(self, u, y):
        """What the MLP must output (standardised) for input u and output y."""
        return self.y_std(y - self.bla(u))

    def forward_standardised(self, u):
        x = self.x_std(u)
        if not len(self.extra):
            return self.net(x)
        return (self.net(x) + sum(m(x) for m in self.extra)) / self.members

    def forward(self, u):
        return self.bla(u) + self.y_std.inverse(self.forward_standardised(u))


class ConstraintLayer(nn.Module):
    """At most N active input components, always the reference's own; amplitudes inside the envelope.

    - selection: the reference's active bins are kept; the remaining N - n_ref slots go to the other bins
      with the largest amplitude; all others are zeroed (a reference with more than N components keeps
      exactly its own, and validate warns). The selection is a hard mask, gradients flow
      through the kept values.
    - envelope (applied first, so a component clipped to nothing never takes a slot): each AC
      component's amplitude is clipped to [0, amp_max[k]] keeping its phase, the DC value to
      [dc_min, dc_max] (the surrogate's training envelope).
    - actuator limit (optional): if the peak |u(t)| over a period exceeds it, the whole signal is scaled
      down to it.
    """

    def __init__(
        self,
        harmonics: int,
        max_components: int,
        allowed_bins: list[int],
        amp_max,
        dc_range,
        peak_limit: float | None = None,
        ref_threshold: float = 1e-9,
    ):
        super().__init__()
        self.h = harmonics
        self.n = max_components
        allowed = torch.zeros(harmonics + 1, dtype=torch.bool)
        allowed[list(allowed_bins)] = True
        self.register_buffer("allowed", allowed)
        # a plain int, not read from the buffer: torch.export cannot specialise on a tensor's value
        self.slots = min(max_components, int(allowed.sum()))
        self.register_buffer("amp_max", torch.as_tensor(amp_max, dtype=torch.float64))  # (H+1,), [0] unused
        self.register_buffer("dc_range", torch.as_tensor(dc_range, dtype=torch.float64))
        self.peak_limit = peak_limit
        self.ref_threshold = ref_threshold
        # 256 samples of one period, where the peak |u(t)| of the actuator limit is looked for; they are
        # kept under the limit times a margin, so that u(t) between them is under the limit too
        th = np.arange(256) * (2 * np.pi / 256)
        self.register_buffer("synth", torch.as_tensor(synthesis_matrix(harmonics, th)))  # (256, F)
        self.peak_margin = sampled_peak_margin(harmonics, 256)

    def bin_amplitudes(self, f):
        """|DC|, |c_k| per bin (..., H+1), differentiable at a zero component."""
        return bin_amplitudes(f, eps=1e-30)

    def reference_bins(self, ref):
        """Boolean mask (B, H+1) of the bins the references themselves occupy."""
        amps = self.bin_amplitudes(ref)
        return amps > self.ref_threshold * amps.amax(-1, keepdim=True)

    def selection(self, u, ref):
        """Boolean mask (B, H+1) of the kept bins."""
        ref_on = self.reference_bins(ref) & self.allowed
        score = self.bin_amplitudes(u).detach().clone()
        score = torch.where(self.allowed, score, torch.full_like(score, -1.0))
        score = torch.where(ref_on, torch.full_like(score, float("inf")), score)
        top = torch.topk(score, self.slots, dim=-1).indices
        keep = torch.zeros_like(ref_on)
        keep.scatter_(-1, top, torch.ones_like(top, dtype=torch.bool))
        keep = keep & (score > -1.0)
        return keep | ref_on

    def clip(self, u):
        """Amplitudes into the envelope, phases kept."""
        dc = torch.clamp(u[..., :1], self.dc_range[0].to(u), self.dc_range[1].to(u))
        amp = self.bin_amplitudes(u)[..., 1:]
        scale = torch.clamp(self.amp_max[1:].to(u) / amp, max=1.0)
        return torch.cat([dc, u[..., 1:] * scale.repeat_interleave(2, dim=-1)], dim=-1)

    def limit_peak(self, u):
        """u brought under the actuator limit where its peak |u(t)| could exceed it (unchanged without
        one, or below it): the AC part scaled, the DC kept (`spectral.limit_swing`, the rule a campaign's
        proposals follow too), on 256 samples a period kept under the limit times
        `spectral.sampled_peak_margin`, so u(t) is under the limit at every instant."""
        if self.peak_limit is None:
            return u
        # a tensor of u's dtype: a Python float is exported to ONNX as a float32 constant, 2e-9 off
        safe = torch.as_tensor(self.peak_limit * self.peak_margin, dtype=u.dtype, device=u.device)
        return limit_swing(u, self.synth.to(u), safe)

    def project(self, u):
        """u into the envelope (`clip`), then under the actuator limit (`limit_peak`): what any input
        harmonicff plays or exports for G, polished or refined, must satisfy; the component set is the
        caller's."""
        return self.limit_peak(self.clip(u))

    def forward(self, u, ref, select: bool = True):
        out = self.clip(u)
        if select:
            keep = self.selection(out, ref)
            fmask = torch.cat([keep[..., :1], keep[..., 1:].repeat_interleave(2, dim=-1)], dim=-1).to(out)
            out = out * fmask
        return self.limit_peak(out)


class GeneratorNet(nn.Module):
    """G: reference spectrum Yr (SI) -> input spectrum U (SI) = BLA^-1(Yr) + MLP correction, then constraints.

    The inverse of the surrogate's linear part is the classical linear feedforward; the MLP (whose last
    layer starts at zero) learns the nonlinear correction through the frozen surrogate.
    """

    def __init__(self, n_features: int, hidden: list[int], activation: str, constraint: ConstraintLayer):
        super().__init__()
        self.bla = BestLinearApproximation((n_features - 1) // 2)
        self.r_std = Standardiser(n_features)
        self.u_std = Standardiser(n_features)
        self.net = mlp(n_features, n_features, hidden, activation)
        self.constraint = constraint
        with torch.no_grad():
            self.net[-1].weight.zero_()
            self.net[-1].bias.zero_()

    def raw(self, ref):
        return self.bla.inverse(ref) + self.u_std.inverse(self.net(self.r_std(ref)))

    def forward(self, ref, constrained: bool = True, select: bool = True):
        """u for references ref; `constrained=False` skips the layer, `select=False` only clips."""
        u = self.raw(ref)
        return self.constraint(u, ref, select=select) if constrained else u
