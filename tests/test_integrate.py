"""The batched RK4 steady state agrees with an independent stiff solver, and with the analytic c(v)."""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from harmonicff.integrate import simulate_periods
from harmonicff.periodic_input import MultisineInput, SampledInput
from harmonicff.plants import EHA, Friction, build_plant
from harmonicff.schemas import EHAPlant, FrictionPlant
from harmonicff.settling import SettleRule, settle
from harmonicff.spectral import sine_features, synthesis_matrix


def settle_chunk(plant, inp, x0=None, on_period=None, **rule):
    """settle() with the rule given as keywords."""
    return settle(plant, inp, SettleRule(**rule), x0=x0, on_period=on_period)


def settle_with(plant, inp, solver, steps_per_period):
    """settle() by a recipe's solver."""
    return settle(plant, inp, SettleRule.from_solver(solver, steps_per_period))


CASES = {
    # plant, f0, H, dt for the agreement test, inputs (k, A, phi) per trajectory, settle tol
    "friction": (
        FrictionPlant(),
        1.0,
        5,
        2.5e-4,
        [[(1, 0.3, 0.4), (3, 0.1, 1.0), (0, 0.05, 0)], [(2, 0.25, 2.0), (5, 0.2, 0.3)]],
        1e-7,
    ),
    # non-saturating EHA inputs (pressures stay inside [P_r, P_s]) so the sqrt stays smooth
    "eha": (EHAPlant(), 5.0, 6, 5e-5, [[(1, 0.08, 0.3), (3, 0.03, 1.2)], [(2, 0.06, 0.0), (1, 0.05, 2.0)]], 1e-5),
}


def numpy_rhs(p, u_of_t):
    """Independent numpy transcription of the paper's equations (DC1-DC2 / EH1-spool2)."""
    if p.kind == "friction":

        def fric(v):
            return (
                p.alpha1 * np.tanh(p.beta1 * v)
                + p.alpha2 * (np.tanh(p.beta2 * v) - np.tanh(p.beta3 * v))
                + p.alpha3 * v
            )

        return lambda t, x: [x[1], p.a1 * u_of_t(t) - p.a1 * fric(x[1]) - p.a2 * x[0]]
    co = p.C_d * p.W / math.sqrt(p.rho)

    def eha(t, s):
        x, v, p1, p2, xs, vs = s
        if xs >= 0:
            q1, q2 = co * xs * math.sqrt(max(2 * (p.P_s - p1), 0)), co * xs * math.sqrt(max(2 * (p2 - p.P_r), 0))
        else:
            q1, q2 = co * xs * math.sqrt(max(2 * (p1 - p.P_r), 0)), co * xs * math.sqrt(max(2 * (p.P_s - p2), 0))
        v1, v2 = p.V0 + p.A_p * x, p.V0 - p.A_p * x
        return [
            v,
            (-p.b_p * v - p.k_p * x + p.A_p * (p1 - p2)) / p.m_p,
            p.beta / v1 * (q1 - p.A_p * v - p.C_i * (p1 - p2) - p.C_e * p1),
            p.beta / v2 * (-q2 + p.A_p * v + p.C_i * (p1 - p2) - p.C_e * p2),
            vs,
            -2 * p.zeta * p.omega_n * vs - p.omega_n**2 * xs + p.k_b * p.omega_n**2 * u_of_t(t),
        ]

    return eha


# the EHA twin (10-28 s) is slow: the default run stays under 10 minutes on 2 cores
@pytest.mark.parametrize("kind", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_steady_state_matches_solve_ivp(kind):
    params, f0, h, dt, comps, tol = CASES[kind]
    plant = build_plant(params)
    feats = np.stack([sine_features(h, c) for c in comps])
    n = round(1 / f0 / dt)
    inp = MultisineInput(feats, h, n, torch.float64, "cpu")
    res = settle_chunk(
        plant,
        inp,
        dt_s=dt,
        steps_per_period=n,
        settle_tol=tol,
        min_settle_periods=2,
        max_settle_periods=60,
        record_periods=1,
        record_samples_per_period=100,
    )
    assert res.converged.all()
    w0 = 2 * math.pi * f0
    for i in range(len(comps)):
        t_end = (res.settle_periods[i] + 1) / f0
        t_rec = res.settle_periods[i] / f0 + np.arange(100) / (100 * f0)

        rhs = numpy_rhs(params, lambda t, i=i: synthesis_matrix(h, np.array([w0 * t]))[0] @ feats[i])
        x0 = plant.rest_state(1, torch.float64, "cpu")[0].numpy()
        sol = solve_ivp(
            rhs, (0, t_end), x0, method="LSODA", rtol=1e-10, atol=1e-12 * np.maximum(1, np.abs(x0)), t_eval=t_rec
        )
        assert sol.success
        y_ref = sol.y[0]
        rel = np.max(np.abs(res.y[i] - y_ref)) / np.max(np.abs(y_ref))
        assert rel <= 1e-5, f"{kind} trajectory {i}: relative deviation {rel:.2e}"


def test_full_analytic_feedforward_tracks_10deg_sine():
    """Friction driven by the untruncated c(v) for 10 deg sin(2 pi t) tracks within 1e-3 deg."""
    plant = Friction(FrictionPlant())
    amp, w = math.radians(10.0), 2 * math.pi
    dt, n = 1e-3, 1000
    t_half = np.arange(2 * n) * dt / 2
    table = plant.analytic_feedforward(t_half, amp, w)[None, :]
    res = settle_chunk(
        plant,
        SampledInput(table, torch.float64, "cpu"),
        dt_s=dt,
        steps_per_period=n,
        settle_tol=1e-8,
        min_settle_periods=2,
        max_settle_periods=40,
        record_periods=1,
        record_samples_per_period=1000,
    )
    assert res.converged.all()
    t = np.arange(1000) * dt
    err_deg = np.degrees(np.max(np.abs(res.y[0] - amp * np.sin(w * t))))
    assert err_deg <= 1e-3, err_deg
    # and it is not trivially small because the input is wrong: drop the friction term and it fails
    lin = ((plant.p.a2 - w**2) / plant.p.a1 * amp * np.sin(w * t_half))[None, :]
    y_lin, _, _ = simulate_periods(
        plant, SampledInput(lin, torch.float64, "cpu"), dt_s=dt, steps_per_period=n, periods=10, samples_per_period=1000
    )
    assert np.degrees(np.max(np.abs(y_lin[0, -1000:] - amp * np.sin(w * t)))) > 0.5


@pytest.mark.parametrize("kind", ["friction", "eha"])
def test_rk4_step_limit_from_linearisation(kind):
    """The RK4 step limit comes from the fastest mode at rest: 166 Hz hydraulic mode / ~313 1/s friction pole."""
    plant = build_plant(FrictionPlant() if kind == "friction" else EHAPlant())
    lam = np.linalg.eigvals(plant.jacobian_at_rest())
    if kind == "eha":
        assert plant.fastest_mode_hz() == pytest.approx(166.2, abs=0.5)
    else:
        # x'' + a1 F'(0) x' + a2 x = 0 with F'(0) = alpha1 beta1 + alpha2 (beta2 - beta3) + alpha3
        p = FrictionPlant()
        c = p.a1 * (p.alpha1 * p.beta1 + p.alpha2 * (p.beta2 - p.beta3) + p.alpha3)
        expect = (-c - math.sqrt(c * c - 4 * p.a2)) / 2
        assert np.min(lam.real) == pytest.approx(expect, rel=1e-9)
    dt = plant.rk4_stable_dt()
    z = lam * dt * 1.01
    assert np.max(np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)) > 1  # just beyond: unstable


def test_eha_faults_are_counted_not_hidden():
    """A saturating current drives pressures out of [P_r, P_s]; every such step is counted."""
    plant = EHA(EHAPlant())
    feats = np.stack([sine_features(6, [(1, 0.5, 0.0)]), sine_features(6, [(1, 0.05, 0.0)])])
    inp = MultisineInput(feats, 6, 4000, torch.float64, "cpu")
    _, _, faults = simulate_periods(plant, inp, dt_s=5e-5, steps_per_period=4000, periods=3, samples_per_period=100)
    assert faults["pressure_out_of_range"][0] > 0 and faults["sqrt_negative"][0] > 0
    assert faults["pressure_out_of_range"][1] == 0 and faults["sqrt_negative"][1] == 0


def test_diverging_trajectory_is_flagged_and_others_unaffected():
    plant = Friction(FrictionPlant())
    n = 200
    t_half = np.arange(2 * n) / (2 * n)
    table = np.stack([0.1 * np.sin(2 * np.pi * t_half), 0.1 * np.sin(2 * np.pi * t_half)])
    table[1, 37] = np.inf
    res = settle_chunk(
        plant,
        SampledInput(table, torch.float64, "cpu"),
        dt_s=1 / n,
        steps_per_period=n,
        settle_tol=1e-6,
        min_settle_periods=1,
        max_settle_periods=30,
        record_periods=1,
        record_samples_per_period=50,
    )
    assert res.diverged.tolist() == [False, True]
    assert res.converged.tolist() == [True, False]
    assert np.isfinite(res.y[0]).all() and np.isnan(res.y[1]).all()
    alone = settle_chunk(
        plant,
        SampledInput(table[:1], torch.float64, "cpu"),
        dt_s=1 / n,
        steps_per_period=n,
        settle_tol=1e-6,
        min_settle_periods=1,
        max_settle_periods=30,
        record_periods=1,
        record_samples_per_period=50,
    )
    assert np.array_equal(alone.y[0], res.y[0])  # a trajectory's numbers do not depend on its batch


# the friction settings the pool tests share (dt 1 ms, 100 samples per period)
FRICTION_POOL_KW = dict(
    dt_s=1e-3,
    settle_tol=1e-5,
    min_settle_periods=1,
    max_settle_periods=20,
    record_periods=1,
    record_samples_per_period=100,
)


def test_pool_refill_gives_identical_results():
    """Integrating 40 trajectories in a refilled pool of 7 gives the same bytes as all at once."""
    from harmonicff.excitation import design
    from harmonicff.schemas import Excitation, FrequencyGrid

    grid = FrequencyGrid(f0_hz=1.0, harmonics=5)
    feats = design(grid, Excitation(samples=40, min_components=1, max_components=3)).features(5)
    plant = Friction(FrictionPlant())
    kw = dict(FRICTION_POOL_KW, steps_per_period=1000)
    a = settle_chunk(plant, MultisineInput(feats, 5, 1000, torch.float64, "cpu"), **kw)
    b = settle_chunk(plant, MultisineInput(feats, 5, 1000, torch.float64, "cpu"), pool=7, **kw)
    assert np.array_equal(a.y, b.y) and np.array_equal(a.settle_periods, b.settle_periods)
    assert len(set(a.settle_periods.tolist())) > 1  # trajectories really finished at different times


def quick_case(kind: str, samples: int):
    """The plant, its quick recipe and `samples` design features (B, F) of that recipe."""
    from harmonicff.excitation import design
    from harmonicff.recipes import load_recipe

    rec, _ = load_recipe(kind, "quick")
    feats = design(rec.grid, rec.excitation.model_copy(update={"samples": samples})).features(rec.grid.harmonics)
    return build_plant(rec.plant), rec, feats


def settled_states(kind: str, samples: int = 24):
    """Plant, recipe, states (B, n) two periods from rest and their period-start inputs (B,): realistic
    points to evaluate a plant at."""

    m, rec, feats = quick_case(kind, samples)
    n, h = rec.steps_per_period, rec.grid.harmonics
    res = settle_with(
        m,
        MultisineInput(feats, h, n, torch.float64, "cpu"),
        rec.solver.model_copy(update={"min_settle_periods": 1, "max_settle_periods": 1}),
        n,
    )
    return m, rec, torch.as_tensor(res.final_state), torch.as_tensor(feats[:, 0])


@pytest.mark.parametrize("kind", ["friction", "eha"])
def test_component_derivative_matches_the_independent_numpy_model(kind):
    """derivative_parts (what the kernel integrates, one division per EHA evaluation) and derivative agree
    with the bench's independent numpy transcription of the paper's equations, and the fault masks on
    components with those on the stacked state."""
    from harmonicff.bench import numpy_derivative

    m, rec, x, u = settled_states(kind)
    parts = torch.stack(m.derivative_parts(x.unbind(dim=1), u), dim=1)
    ref = numpy_derivative(rec.plant)(x.numpy(), u.numpy())
    scale = np.abs(ref).max(axis=0) + 1e-30  # per state component: pressures' rates ~1e9, positions' ~1e-1
    assert np.max(np.abs(parts.numpy() - ref) / scale) < 1e-12
    assert torch.equal(m.derivative(x, u), parts)
    for name, mask in m.fault_masks(x).items():
        assert torch.equal(m.fault_masks_parts(x.unbind(dim=1))[name], mask)


class OnlyStackedDerivative:
    """A user's plant as the protocol describes it: derivative(x (B, n), u), no component methods."""

    def __init__(self, plant):
        self.inner, self.kind, self.fault_names = plant, "python", plant.fault_names
        self.state_names, self.n_states = plant.state_names, plant.n_states

    def derivative(self, x, u):
        return self.inner.derivative(x, u)

    def fault_masks(self, x):
        return self.inner.fault_masks(x)

    def output(self, x):
        return x[:, 0]


@pytest.mark.parametrize("kind", ["friction", "eha"])
def test_a_plant_with_only_a_stacked_derivative_integrates_bitwise_the_same(kind):
    """The integrator's component form falls back to derivative(x, u) on the stacked state for a plant
    without derivative_parts, through the same floating-point operations: identical bytes, faults too."""
    from harmonicff.integrate import rk4_period

    m, rec, feats = quick_case(kind, samples=6)
    n, h = rec.steps_per_period, rec.grid.harmonics
    x = m.rest_state(6, torch.float64, "cpu")
    table = MultisineInput(feats, h, n, torch.float64, "cpu").half_step_table(torch.arange(6))[:800]  # 400 steps
    out = []
    for plant in (m, OnlyStackedDerivative(m)):
        faults = {nm: torch.zeros(6, dtype=torch.int32) for nm in m.fault_names}
        xe, y = rk4_period(plant, x, table, dt=rec.solver.dt_s, stride=10, faults=faults)
        out.append((xe, y, faults))
    assert torch.equal(out[0][0], out[1][0]) and torch.equal(out[0][1], out[1][1])
    assert all(torch.equal(out[0][2][nm], out[1][2][nm]) for nm in m.fault_names)
    assert not torch.equal(out[0][0], x)  # it moved


@pytest.mark.parametrize("plant", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_a_compiled_kernel_holds_the_plant_parameters_as_constants_with_the_same_numbers(plant):
    """step_function's kernel is traced with the plant's parameters as constants (no float inputs to wrap
    in tensors at every call): bit for bit what the kernel traced with them as inputs gives, faults too."""
    from harmonicff.integrate import kernel_tracing, make_multistep_synth, rk4_period, step_function

    m, rec, feats = quick_case(plant, samples=6)
    n, h, dt = rec.steps_per_period, rec.grid.harmonics, rec.solver.dt_s
    inp = MultisineInput(feats, h, n, torch.float64, "cpu")
    f = torch.as_tensor(feats.T.copy())
    x0 = m.rest_state(6, torch.float64, "cpu")

    def period(kernel):
        faults = {nm: torch.zeros(6, dtype=torch.int32) for nm in m.fault_names}
        advance = step_function(m, dt, "compile", 2, synth=True)
        with torch.no_grad():
            if kernel is not None:  # the same function traced with floats as inputs, in its place
                step_function.__globals__["_COMPILED"][(m.identity(), float(dt), 2, True)] = kernel
            try:
                x, y = rk4_period(
                    m, x0, f, dt=dt, stride=2, faults=faults or None, backend="compile", basis=inp.basis_closed
                )
                x, y = rk4_period(
                    m, x, f, dt=dt, stride=2, faults=faults or None, backend="compile", basis=inp.basis_closed
                )
            finally:
                step_function.__globals__["_COMPILED"][(m.identity(), float(dt), 2, True)] = advance
        return x, y, faults

    unspecialised = torch.compile(make_multistep_synth(m, dt, 2, components=True), dynamic=True)
    with torch._dynamo.config.patch(specialize_float=False), torch.no_grad():  # traced here, floats as inputs
        unspecialised(
            x0.T.contiguous(), f, inp.basis_closed[:5], tuple(torch.zeros(6, dtype=torch.int32) for _ in m.fault_names)
        )
    with torch._dynamo.config.patch(specialize_float=False, error_on_recompile=True):
        xa, ya, fa = period(unspecialised)
    xb, yb, fb = period(None)
    assert torch.equal(xa, xb) and torch.equal(ya, yb) and not torch.equal(xb, x0)
    assert all(torch.equal(fa[nm], fb[nm]) for nm in m.fault_names)

    def python_calls(kernel) -> int:  # Python-level calls in one call of a warm kernel
        import sys

        args = (x0.T.contiguous(), f, inp.basis_closed[:5], ())
        with torch.no_grad():
            kernel(*args)
            calls = []
            sys.setprofile(lambda frame, event, arg: calls.append(event) if event in ("call", "c_call") else None)
            try:
                kernel(*args)
            finally:
                sys.setprofile(None)
        return len(calls)

    with torch._dynamo.config.patch(specialize_float=False):
        floats_as_inputs = python_calls(unspecialised)
    with kernel_tracing("compile"):  # as rk4_period calls it
        assert python_calls(step_function(m, dt, "compile", 2, synth=True)) < floats_as_inputs


@pytest.mark.parametrize(
    "plant,tol",
    [
        ("friction", 1e-12),  # rad: fusion changes no rounding for this plant (measured 1e-16)
        # m: inductor's sqrt/division round differently from eager's, and the sqrt clip amplifies it
        # (1.3e-7 m after two periods, the same with one step per call); a cold compile takes ~50 s: slow
        pytest.param("eha", 1e-6, marks=pytest.mark.slow),
    ],
)
def test_compiled_multistep_kernel_matches_eager(plant, tol):
    """The compiled kernel (2 fused steps per call, input synthesised in the kernel from the features,
    a batch of 1 run as 2) settles every trajectory like eager RK4 on the half-step table."""
    from harmonicff.integrate import steps_per_call

    m, rec, feats = quick_case(plant, samples=9)
    n, h = rec.steps_per_period, rec.grid.harmonics
    samples = 100 if plant == "friction" else rec.solver.record_samples_per_period  # an even output stride
    assert steps_per_call(n // samples, "compile") == 2  # so the calls really fuse steps

    def run(feats, **update):
        sol = rec.solver.model_copy(update={"record_samples_per_period": samples, **update})
        return settle_with(m, MultisineInput(feats, h, n, torch.float64, "cpu"), sol, n)

    eager = run(feats, backend="eager")
    comp = run(feats, backend="compile", chunk_size=4)
    assert np.max(np.abs(comp.y - eager.y)) < tol
    assert np.array_equal(comp.settle_periods, eager.settle_periods)
    assert len(set(eager.settle_periods.tolist())) > 1  # the pool was refilled and drained
    one = run(feats[-1:], backend="compile")
    assert np.max(np.abs(one.y[0] - eager.y[-1])) < tol  # a batch of one
    for name, counts in eager.faults.items():  # the fault counters are carried through the fused steps
        assert np.abs(comp.faults[name] - counts).max() <= 0.01 * max(1, counts.max())


def paper_inputs(plant: str, seed: int, rows: int = 48):
    """(the paper recipe with a design of 1 000 signals, `rows` of its inputs drawn with `seed`)."""
    from harmonicff import excitation
    from harmonicff.recipes import load_recipe

    rec, _ = load_recipe(plant, "paper", {"excitation": {"samples": 1000}})
    des = excitation.design(rec.grid, rec.excitation)
    return rec, des.features(rec.grid.harmonics)[np.random.default_rng(seed).choice(des.size, rows, replace=False)]


@pytest.mark.parametrize(
    "plant",
    [
        "friction",
        # the EHA's 6-state stiff pressure dynamics need ~1 min eager at its recipe's step: slow
        pytest.param("eha", marks=pytest.mark.slow),
    ],
)
def test_recipe_precision_is_the_measured_choice(plant):
    """float32 where it stays well inside the settling tolerance of float64, float64 where it does not.

    The paper-scale recipe of each plant names a dtype; run the same design rows to steady state in both
    precisions and check the recipe's choice: float32 only if its steady state is within settle_tol / 10.
    """
    from harmonicff.integrate import DTYPES

    rec, feats = paper_inputs(plant, seed=0)
    n = rec.steps_per_period
    out = {}
    for dt in ("float64", "float32"):
        sol = rec.solver.model_copy(update={"dtype": dt, "backend": "eager", "chunk_size": 48})
        with torch.no_grad():
            out[dt] = settle_with(
                build_plant(rec.plant), MultisineInput(feats, rec.grid.harmonics, n, DTYPES[dt], "cpu"), sol, n
            )
    ok = out["float64"].converged & out["float32"].converged
    err = np.abs(out["float32"].y[ok] - out["float64"].y[ok]).max()
    fits = err < 0.1 * rec.solver.settle_tol
    assert (rec.solver.dtype == "float32") == fits, f"float32 error {err:.3g} vs settle_tol {rec.solver.settle_tol:g}"


# the EHA's recipe runs its compiled kernel presettled: a cold compile of its two kernels and eager float64
# periods at 50 us take minutes: slow
@pytest.mark.parametrize("plant", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_the_paper_recipes_solver_as_it_runs_settles_where_float64_eager_does(plant):
    """The paper recipe's solver as `simulate` runs it (friction: compiled float32; EHA: compiled float64)
    against the same settling rule run eagerly in float64, on 48 of its design's inputs: every trajectory
    settles in both, at least 90 % end within a tenth of the settling tolerance of each other and all
    within the tolerance. (How far presettling leaves the EHA from its steady state is
    test_presettled_eha_paper_data_is_no_farther_from_steady_state's.)"""
    from harmonicff.integrate import DTYPES

    rec, feats = paper_inputs(plant, seed=1)
    assert rec.solver.backend == "compile"
    n, h, m = rec.steps_per_period, rec.grid.harmonics, build_plant(rec.plant)
    reference = rec.solver.model_copy(update={"dtype": "float64", "backend": "eager"})
    out = {}
    with torch.no_grad():
        for name, sol in (("recipe", rec.solver), ("float64 eager", reference)):
            inp = MultisineInput(feats, h, n, DTYPES[sol.dtype], "cpu")
            out[name] = settle(m, inp, SettleRule.from_solver(sol, n))
    a, b = out["recipe"], out["float64 eager"]
    assert a.converged.all() and b.converged.all()
    tol = rec.solver.settle_tol
    # rounding may flip a settling decision (the coarse run's acceptance, or the stop) where a change lands
    # at its tolerance: such a trajectory stays within the tolerance, nearly all others within a tenth of it
    err = np.abs(a.y - b.y).max(axis=1)
    near = err < 0.1 * tol
    assert near.mean() >= 0.9 and err.max() < tol, f"{(~near).sum()} of 48 beyond tol / 10; {err.max():.3g} vs {tol:g}"


# (plant, share recorded on the first fine period at least, cost against plain settling at most): the EHA's
# coarse and fine steady states agree within its tolerance, so it saves; the friction plant's Coulomb
# kink makes its coarse steady state differ by more than its tolerance, so it saves nothing (and its
# recipes leave presettling off)
PRESETTLE_GAIN = {"friction": (0.1, 1.1), "eha": (0.9, 0.5)}


# the EHA twin (10-28 s) is slow: the default run stays under 10 minutes on 2 cores
@pytest.mark.parametrize("kind", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_presettling_records_the_same_steady_state_at_dt(kind):
    """Presettling at 5 x dt then recording at dt ends where plain settling ends (within the settling
    tolerance of each other). For the EHA nearly every trajectory passes the check of its first fine
    period against its last coarse one, at under half the dt-steps; had the coarse step read the wrong
    input rows, that check would fail and nothing would be saved."""

    m, rec, feats = quick_case(kind, 32)
    # eight inputs that settle in 3-6 periods from rest (the slowest of the 32 need up to 39; eager EHA
    # steps cost ~0.6 ms at small batches, and this test has to stay short)
    feats = feats[[2, 4, 7, 8, 19, 23, 24, 28]]
    n, h = rec.steps_per_period, rec.grid.harmonics
    sol = rec.solver.model_copy(update={"presettle_factor": 1, "presettle_tol": None, "max_settle_periods": 40})
    inp = MultisineInput(feats, h, n, torch.float64, "cpu")
    base = settle_with(m, inp, sol, n)
    pre = settle_with(m, inp, sol.model_copy(update={"presettle_factor": 5}), n)
    assert base.converged.all() and pre.converged.all()
    assert (pre.presettle_periods >= 2).all() and (base.presettle_periods == 0).all()
    # each within about the tolerance of the steady state (the rule sees slow modes only by their change)
    assert np.abs(pre.y - base.y).max() < 2 * sol.settle_tol
    first, gain = PRESETTLE_GAIN[kind]
    assert np.mean(pre.settle_periods == 0) >= first  # recorded on the first fine period
    cost = pre.settle_periods + 1 + pre.presettle_periods / 5
    assert cost.mean() < gain * (base.settle_periods + 1).mean()


def test_presettling_pool_refill_and_rejected_coarse_states_are_bitwise_exact():
    """A pool smaller than the chunk gives bitwise the same presettled results; a plant whose every state is
    a fault rejects every coarse end state, so every trajectory is run again from rest at dt: bitwise what
    plain settling gives, each counted in presettle_rejected after one coarse period."""
    from harmonicff.excitation import design
    from harmonicff.schemas import Excitation, FrequencyGrid

    class AlwaysFaulty(Friction):
        fault_names = (*Friction.fault_names, "always")

        def fault_masks_parts(self, s):
            return {**super().fault_masks_parts(s), "always": torch.ones_like(s[0], dtype=torch.bool)}

    grid = FrequencyGrid(f0_hz=2.0, harmonics=5)
    feats = design(grid, Excitation(samples=16, min_components=1, max_components=3)).features(5)
    kw = dict(FRICTION_POOL_KW, steps_per_period=500, presettle_factor=5)
    plant = Friction(FrictionPlant())
    a = settle_chunk(plant, MultisineInput(feats, 5, 500, torch.float64, "cpu"), **kw)
    b = settle_chunk(plant, MultisineInput(feats, 5, 500, torch.float64, "cpu"), pool=5, **kw)
    for name in ("y", "settle_periods", "presettle_periods", "final_state"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert len(set(a.presettle_periods.tolist())) > 1 and len(set(a.settle_periods.tolist())) > 1
    # recorded at every step (stride 1, which 5 does not divide), the checks compare the same samples
    # (every 5th step), so the same periods are run and the common samples agree bitwise
    dense = settle_chunk(
        plant, MultisineInput(feats, 5, 500, torch.float64, "cpu"), **{**kw, "record_samples_per_period": 500}
    )
    assert np.array_equal(dense.settle_periods, a.settle_periods)
    assert np.array_equal(dense.presettle_periods, a.presettle_periods)
    assert np.array_equal(dense.y[:, ::5], a.y)

    faulty = AlwaysFaulty(FrictionPlant())
    # at least 4 periods before a check passes: a rejected run gets no credit for its coarse period (with
    # it, a run settled in 3 fine periods would pass where plain settling may not)
    kw["min_settle_periods"] = 4
    plain = settle_chunk(faulty, MultisineInput(feats, 5, 500, torch.float64, "cpu"), **{**kw, "presettle_factor": 1})
    rejected = settle_chunk(faulty, MultisineInput(feats, 5, 500, torch.float64, "cpu"), pool=5, **kw)
    assert rejected.presettle_rejected.all() and (rejected.presettle_periods == 1).all()
    for name in ("y", "settle_periods", "final_state"):
        assert np.array_equal(getattr(plain, name), getattr(rejected, name)), name
    # only the fine steps count faults: the always-on mask counts every one of them
    assert np.array_equal(rejected.faults["always"], 500 * (rejected.settle_periods + 1))


@pytest.mark.slow
def test_presettled_eha_paper_data_is_no_farther_from_steady_state():
    """At the paper recipe (compiled, presettling at 10 x dt to 1e-6 m) on 1 024 of its inputs: against a
    reference run on for up to 150 more periods to 1e-10 m, the presettled records are no farther from the
    steady state than plain settling's (share beyond settle_tol, 99th percentile), for at most 3/4 of its
    dt-steps."""
    from harmonicff.excitation import design
    from harmonicff.recipes import load_recipe

    rec, _ = load_recipe("eha", "paper")
    sol, n, h = rec.solver, rec.steps_per_period, rec.grid.harmonics
    feats = design(rec.grid, rec.excitation.model_copy(update={"samples": 1024})).features(h)
    plant = build_plant(rec.plant)
    inp = MultisineInput(feats, h, n, torch.float64, "cpu")
    with torch.no_grad():
        pre = settle_with(plant, inp, sol, n)
        base = settle_with(plant, inp, sol.model_copy(update={"presettle_factor": 1}), n)
        ref = settle_chunk(
            plant,
            inp,
            dt_s=sol.dt_s,
            steps_per_period=n,
            settle_tol=1e-10,
            min_settle_periods=2,
            max_settle_periods=150,
            record_periods=1,
            record_samples_per_period=sol.record_samples_per_period,
            x0=torch.as_tensor(base.final_state),
            backend=sol.backend,
        )
    d_pre = np.abs(pre.y - ref.y).max(axis=1)
    d_base = np.abs(base.y - ref.y).max(axis=1)
    tol = sol.settle_tol
    assert np.mean(d_pre > tol) <= np.mean(d_base > tol)
    assert np.quantile(d_pre, 0.99) <= np.quantile(d_base, 0.99)
    cost = pre.settle_periods + 1 + pre.presettle_periods / sol.presettle_factor
    assert cost.mean() <= 0.75 * (base.settle_periods + 1).mean()


def test_the_pool_flags_a_row_with_any_nan_or_inf_and_measures_change_as_the_elementwise_max():
    """settling.finite_rows and largest_change, which the pool judges every period with, against the
    elementwise definitions: each NaN or inf anywhere in a row's state or samples flags that row alone."""
    from harmonicff.settling import finite_rows, largest_change

    rng = np.random.default_rng(3)
    x = torch.as_tensor(rng.normal(scale=1e7, size=(40, 6)))  # pressures in Pa beside positions in m
    y = torch.as_tensor(rng.normal(scale=1e-2, size=(40, 200)))
    bad_cells = [(1, "x", 0, np.nan), (5, "y", 199, np.inf), (9, "y", 0, -np.inf), (20, "x", 5, np.inf)]
    bad_cells += [(21, "x", 0, np.inf), (21, "y", 3, -np.inf)]  # inf - inf in the sum: still flagged
    for r, where, c, v in bad_cells:
        (x if where == "x" else y)[r, c] = v
    expect = torch.isfinite(x).all(dim=1) & torch.isfinite(y).all(dim=1)
    assert torch.equal(finite_rows(x, y), expect) and int((~expect).sum()) == 5
    prev = torch.as_tensor(rng.normal(scale=1e-2, size=(40, 200)))
    prev[7] = float("nan")  # no previous period yet: not settled
    want = (y - prev).abs().amax(dim=1)
    got = largest_change(y, prev)
    assert torch.equal(got[~torch.isnan(want)], want[~torch.isnan(want)]) and torch.isnan(got[7])
    assert torch.equal(torch.isnan(got), torch.isnan(want))


@pytest.mark.parametrize("plant_cls,spec", [(Friction, FrictionPlant), (EHA, EHAPlant)], ids=["friction", "eha"])
def test_the_eager_step_evaluates_the_fault_masks_once_a_step_and_counts_each(plant_cls, spec, monkeypatch):
    """Eager runs every call it is given: the masks of one state are evaluated once per step, not once
    per fault name (never for a plant without faults), and each fault's count is the number of steps its
    mask held, in int32: the saturating EHA input leaves [P_r, P_s] on some steps, the zero input on none."""
    plant = plant_cls(spec())
    calls = []
    every = plant.fault_masks_parts

    def counted(s):
        calls.append(1)
        return every(s)

    monkeypatch.setattr(plant, "fault_masks_parts", counted)
    n, f0 = (200, 1.0) if plant_cls is Friction else (2000, 5.0)  # RK4-stable steps: 5 ms, 100 us
    feats = np.stack([sine_features(6, [(1, 0.5, 0.0)]), np.zeros(13)])
    inp = MultisineInput(feats, 6, n, torch.float64, "cpu")
    _, _, faults = simulate_periods(plant, inp, dt_s=1 / (n * f0), steps_per_period=n, periods=1, samples_per_period=10)
    assert len(calls) == (n if plant.fault_names else 0)
    assert set(faults) == set(plant.fault_names) and all(c.dtype == np.int32 for c in faults.values())
    assert all(0 <= c[0] <= n and c[1] == 0 for c in faults.values())
    if plant.fault_names:
        assert 0 < faults["pressure_out_of_range"][0] < n
