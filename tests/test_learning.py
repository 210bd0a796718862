"""The learning stages learn what they should: an inverse, a constraint, a weighted trade-off."""

import math
import os

import numpy as np
import pytest
import torch

from harmonicff.errors import UserError
from harmonicff.learning import fit_generator
from harmonicff.nets import ConstraintLayer, Surrogate
from harmonicff.progress import SilentProgress
from harmonicff.schemas import FrequencyGrid, Generator, Network, ReferenceClass
from harmonicff.spectral import bin_amplitudes, synthesise
from harmonicff.training import train

GRID = FrequencyGrid(f0_hz=1.0, harmonics=2)


def linear_surrogate(A: np.ndarray, b: np.ndarray) -> Surrogate:
    s = Surrogate(A.shape[0], [], "relu").double()
    with torch.no_grad():
        s.bla.dc.zero_()  # no linear part: the map is exactly A u + b
        s.net[0].weight.copy_(torch.as_tensor(A))
        s.net[0].bias.copy_(torch.as_tensor(b))
    return s


def gen_cfg(weights=None, n_refs=2000, epochs=300, lr=1e-2):
    return Generator(
        network=Network(
            hidden=[],
            activation="relu",
            epochs=epochs,
            batch_size=128,
            lr=lr,
            lr_schedule="onecycle",
            patience=epochs,
            val_fraction=0.1,
        ),
        references=ReferenceClass(
            fundamental=1,
            amplitude=(0.5, 1.5),
            extra_harmonics=[0, 2],
            max_extra=2,
            dc_amplitude=(-0.5, 0.5),
            samples=n_refs,
        ),
        max_components=3,
        bin_weights=weights or {},
    )


OPEN_ENVELOPE = {"amp_max": [1e6] * 3, "dc_range": [-1e6, 1e6]}


def test_generator_recovers_inverse_of_linear_surrogate():
    rng = np.random.default_rng(0)
    A = np.eye(5) + 0.3 * rng.normal(size=(5, 5))
    b = 0.1 * rng.normal(size=5)
    sur = linear_surrogate(A, b)
    gen, sur, res, refs, val = fit_generator(sur, GRID, gen_cfg(), OPEN_ENVELOPE, 1.0, SilentProgress())
    r = torch.as_tensor(val)
    with torch.no_grad():
        u = gen(r).numpy()
    u_true = np.linalg.solve(A, (val - b).T).T
    rel = np.max(np.abs(u - u_true)) / np.max(np.abs(u_true))
    assert rel < 1e-3, rel


def test_jff_weights_change_which_bin_error_is_smallest():
    """One input coefficient drives both output bins, so the error must be shared; weights decide how."""
    A = np.zeros((5, 5))
    A[0, 0] = 1
    A[1, 1] = A[2, 2] = 1  # bin 1 follows u_1
    A[3, 1] = A[4, 2] = 1  # bin 2 follows u_1 as well
    sur = linear_surrogate(A, np.zeros(5))
    errs = {}
    for favour in (1, 2):
        w = {favour: 10.0}
        gen, sur2, _, _, val = fit_generator(sur, GRID, gen_cfg(w, epochs=150), OPEN_ENVELOPE, 1.0, SilentProgress())
        with torch.no_grad():
            y = sur2(gen(torch.as_tensor(val))).numpy()
        e = bin_amplitudes(y - val)
        errs[favour] = e.mean(axis=0)
        # the weighted optimum u = (w1 r1 + w2 r2) / (w1 + w2): bin errors in ratio w_other / w_favoured
        assert errs[favour][favour] < errs[favour][3 - favour] / 5
    assert np.argmin(errs[1][1:]) != np.argmin(errs[2][1:])


@pytest.mark.parametrize("n", [1, 2, 3])
def test_constraint_layer_components_reference_envelope(n):
    h = 5
    amp_max = np.array([0.0, 0.3, 0.2, 0.1, 0.3, 0.05])
    layer = ConstraintLayer(h, n, list(range(h + 1)), amp_max, [-0.1, 0.2]).double()
    rng = np.random.default_rng(n)
    u = torch.as_tensor(rng.normal(size=(500, 2 * h + 1)))
    ref = np.zeros((500, 2 * h + 1))
    ref_bins = []
    for i in range(500):
        ks = rng.choice(np.arange(1, h + 1), size=rng.integers(1, n + 1), replace=False)
        ref_bins.append(set(ks.tolist()))
        for k in ks:
            ref[i, 2 * k - 1], ref[i, 2 * k] = rng.normal(size=2)
    with torch.no_grad():
        out = layer(u, torch.as_tensor(ref)).numpy()
    amps = bin_amplitudes(out)
    active = amps > 0
    assert active.sum(axis=1).max() <= n
    for i in range(500):
        assert ref_bins[i] <= set(np.flatnonzero(active[i]).tolist())  # the reference's bins are kept
    assert np.all(amps[:, 1:] <= amp_max[1:] * (1 + 1e-12))
    assert np.all(out[:, 0] >= -0.1) and np.all(out[:, 0] <= 0.2)
    # clipping keeps the phase of each kept component
    ui = u.numpy()
    kept = active[:, 1:]
    ph_in = np.arctan2(ui[:, 2::2], ui[:, 1::2])[kept]
    ph_out = np.arctan2(out[:, 2::2], out[:, 1::2])[kept]
    assert np.allclose(np.angle(np.exp(1j * (ph_in - ph_out))), 0, atol=1e-9)
    # the extra slots go to the largest remaining components, judged after clipping to the envelope
    i = 0
    with torch.no_grad():
        clipped = layer.clip(u).numpy()
    others = [k for k in np.argsort(-bin_amplitudes(clipped[i])) if k not in ref_bins[i]]
    want = ref_bins[i] | set(int(k) for k in others[: n - len(ref_bins[i])])
    assert set(np.flatnonzero(active[i]).tolist()) == want


def test_peak_input_limit():
    layer = ConstraintLayer(3, 4, [0, 1, 2, 3], [0, 10, 10, 10], [-10, 10], peak_limit=0.5).double()
    u = torch.as_tensor([[0.2, 1.0, 0.0, 0.0, 0.5, 0.3, 0.0]])
    with torch.no_grad():
        out = layer(u, torch.as_tensor([[0, 1.0, 0, 0, 0, 0, 0]]))
    th = torch.linspace(0, 2 * math.pi, 4097, dtype=torch.float64)
    x = out[0, 0] + sum(out[0, 2 * k - 1] * torch.cos(k * th) - out[0, 2 * k] * torch.sin(k * th) for k in (1, 2, 3))
    assert float(x.abs().max()) == pytest.approx(0.5, rel=2e-3)


def test_the_actuator_limit_holds_between_the_layers_samples():
    """limit_peak looked for the peak on 256 samples a period only: a 6-harmonic input went up to 0.27 %
    past the limit between them. It now keeps the samples under the limit times the sampled peak's
    margin, so u(t) is under it at every instant, and is scaled no further than that margin."""
    H, limit = 6, 1.0
    layer = ConstraintLayer(H, H + 1, list(range(H + 1)), [0] + [10.0] * H, [-10, 10], peak_limit=limit).double()
    u = torch.as_tensor(np.random.default_rng(5).normal(size=(2000, 2 * H + 1)))
    u[:, -2:] *= 4.0  # the top harmonic large: where samples miss the peak most
    with torch.no_grad():
        out = layer.limit_peak(u).numpy()
    dense = np.abs(synthesise(out, H, 16384)).max(axis=1)
    assert dense.max() <= limit and dense.min() >= limit * (1 - 0.5 * (np.pi * H / 256) ** 2) * (1 - 1e-3)


def test_the_actuator_limit_keeps_the_dc_and_scales_the_swing():
    """limit_peak scaled the whole signal, DC included: an offset that holds the load (a vertical axis's
    gravity) was shrunk with the swing. It now scales the AC part alone, by one factor, as little as the
    limit takes; without DC that is the whole-signal scaling of before (to rounding); a DC at the limit
    by itself is scaled whole; the gradient G trains through stays finite where samples are zero."""
    H, limit = 6, 1.0
    layer = ConstraintLayer(H, H + 1, list(range(H + 1)), [0] + [10.0] * H, [-10, 10], peak_limit=limit).double()
    u = torch.as_tensor(np.random.default_rng(7).normal(size=(1000, 2 * H + 1)))
    u[:, 0] = 0.4 * limit
    u[:5, 1:] = 0.0  # pure DC: every AC sample zero
    u.requires_grad_(True)
    out = layer.limit_peak(u)
    out.sum().backward()
    assert torch.isfinite(u.grad).all()
    out, u = out.detach().numpy(), u.detach().numpy()
    dense = np.abs(synthesise(out, H, 16384)).max(axis=1)
    assert dense.max() <= limit and np.array_equal(out[:, 0], u[:, 0])
    scaled = np.abs(synthesise(u, H, 16384)).max(axis=1) > limit
    ratio = out[scaled, 1:] / u[scaled, 1:]
    assert scaled.sum() > 500 and np.allclose(ratio, ratio[:, :1], rtol=1e-12) and (ratio < 1).all()
    assert dense[scaled].min() >= limit * (1 - 0.5 * (np.pi * H / 256) ** 2) * (1 - 1e-3)  # as little as it takes
    no_dc = u.copy()
    no_dc[:, 0] = 0.0
    with torch.no_grad():
        got = layer.limit_peak(torch.as_tensor(no_dc)).numpy()
    peak = np.abs(synthesise(no_dc, H, 256)).max(axis=1, keepdims=True)
    np.testing.assert_allclose(
        got, no_dc * np.minimum(limit * layer.peak_margin / np.maximum(peak, 1e-300), 1.0), rtol=1e-12, atol=1e-15
    )
    at_limit = u.copy()
    at_limit[:, 0] = 1.5 * limit
    with torch.no_grad():
        whole = layer.limit_peak(torch.as_tensor(at_limit)).numpy()
    assert np.abs(synthesise(whole, H, 16384)).max() <= limit


def test_nan_loss_stops_training_with_clear_error():
    model = torch.nn.Linear(2, 2)
    cfg = Network(hidden=[], epochs=3, batch_size=4, patience=3)

    def loss(rows):
        return (model(torch.ones(len(rows), 2)) * float("nan")).sum()

    with pytest.raises(UserError, match="loss became nan at epoch 1"):
        train(model, loss, torch.arange(8), torch.arange(8, 10), cfg)


def _toy_training(checkpoint=None, stop_at=None, log=None):
    """A small net on a fixed nonlinear map with a random augmentation generator; KeyboardInterrupt at
    epoch `stop_at` stands in for a kill."""
    torch.manual_seed(0)
    x = torch.randn(256, 3, dtype=torch.float32)
    y = torch.tanh(x @ torch.tensor([[1.0], [-2.0], [0.5]])) + 0.1 * x[:, :1] ** 2
    model = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
    aug = torch.Generator().manual_seed(7)
    cfg = Network(hidden=[16], epochs=35, batch_size=32, lr=3e-3, lr_schedule="onecycle", patience=35)

    def loss(rows):
        noise = 0.01 * torch.randn(len(rows), 1, generator=aug) if model.training else 0.0
        return torch.mean((model(x[rows]) - y[rows] - noise) ** 2)

    def on_epoch(rec):
        if rec["epoch"] == stop_at:
            raise KeyboardInterrupt

    res = train(model, loss, torch.arange(200), torch.arange(200, 256), cfg, on_epoch=on_epoch,
                checkpoint=checkpoint, rngs=(aug,), log=log)  # fmt: skip
    return model, res


def test_a_killed_training_resumes_from_its_checkpoint_to_the_same_weights(tmp_path):
    whole, res = _toy_training()
    ck = tmp_path / "checkpoint.pt"
    with pytest.raises(KeyboardInterrupt):
        _toy_training(checkpoint=ck, stop_at=27)  # the last checkpoint was written after epoch 20
    said = []
    resumed, res2 = _toy_training(checkpoint=ck, log=said.append)
    assert said == [f"resuming training from the checkpoint at epoch 20 ({ck})"]
    for a, b in zip(whole.state_dict().values(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert (res2.best_epoch, res2.best_val, res2.epochs_run) == (res.best_epoch, res.best_val, res.epochs_run)
    assert [h["val"] for h in res2.history] == [h["val"] for h in res.history]
    # a damaged checkpoint is reported and training starts over, to the same weights again
    ck.write_bytes(b"not a checkpoint")
    said.clear()
    again, _ = _toy_training(checkpoint=ck, log=said.append)
    assert len(said) == 1 and "not used" in said[0] and "training from the start" in said[0]
    assert all(torch.equal(a, b) for a, b in zip(whole.state_dict().values(), again.state_dict().values(), strict=True))


FIT_THRICE = """
import sys
import numpy as np, torch
import harmonicff as hff
from harmonicff.recipes import load_recipe
rec, _ = load_recipe(sys.argv[1], "quick")
rng = np.random.default_rng(3)
U = rng.normal(size=(600, rec.grid.n_features))
Y = np.tanh(U) * 1e-3
Y[:, 0] += 0.3 + 2.0 * U[:, 0]
fits = [hff.fit_surrogate(U, Y, rec).model.state_dict() for _ in range(3)]
print(*[sum(not torch.equal(v, f[k]) for k, v in fits[0].items()) for f in fits[1:]])
"""


@pytest.mark.parametrize("plant", ["friction", "eha"])
def test_a_surrogate_fitted_again_in_the_same_process_has_the_same_bits(plant):
    """Three fits of the same arrays in one fresh process give one model, every tensor bit for bit. The BLA's
    DC line came from LAPACK's least squares (MKL gels), whose first call in a process differed from the
    later ones in the last bits: the stage's model and the API's then differed on one buffer."""
    import subprocess
    import sys

    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.run([sys.executable, "-c", FIT_THRICE, plant], capture_output=True, text=True, timeout=300, env=env)
    assert p.stdout.split() == ["0", "0"], p.stdout + p.stderr  # tensors that differ from the first fit's


def test_the_surrogates_linear_part_is_the_least_squares_line():
    """The DC line of the BLA is the least-squares line (numpy's polyfit agrees); without DC excitation it is
    the mean output and no slope."""
    from harmonicff.nets import BestLinearApproximation

    rng = np.random.default_rng(3)
    u = rng.normal(size=(600, 5))
    y = rng.normal(size=(600, 5)) * 1e-3
    y[:, 0] = 0.3 + 2.0 * u[:, 0] + 1e-3 * rng.normal(size=600)
    dc = BestLinearApproximation(2).fit(torch.as_tensor(u), torch.as_tensor(y)).dc
    slope, offset = np.polyfit(u[:, 0], y[:, 0], 1)
    np.testing.assert_allclose(dc.numpy(), [offset, slope], rtol=1e-12)
    flat = u.copy()
    flat[:, 0] = 0.7
    dc = BestLinearApproximation(2).fit(torch.as_tensor(flat), torch.as_tensor(y)).dc
    assert dc[1].item() == 0.0 and dc[0].item() == pytest.approx(y[:, 0].mean(), rel=1e-14)
