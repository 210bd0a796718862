"""Pydantic v2 schemas: every configuration object of harmonicff, validated once at the edge.

All models are frozen and forbid unknown keys, so a typo in a recipe is refused rather than ignored.
Units are SI inside (rad, m, A, Pa, s, Hz); each field's description names its unit.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    SerializerFunctionWrapHandler,
    Strict,
    ValidationError,
    ValidationInfo,
    create_model,
    field_validator,
    model_serializer,
    model_validator,
)

from .units import UNITS, check_display, display_scale_between, known

TWO_PI = 2.0 * math.pi

# Strict scalars: a recipe's `samples = true` or `samples = "800"` is refused, not read as 1 or 800
# (an int is still accepted where a float is asked for).
Float = Annotated[float, Strict()]
Int = Annotated[int, Strict()]
Bool = Annotated[bool, Strict()]


def _ordered(value: tuple[float, float], info: ValidationInfo) -> tuple[float, float]:
    lo, hi = value
    if lo >= hi:
        raise ValueError(f"{info.field_name} is inverted or empty: ({lo}, {hi}); give (low, high) with low < high")
    return (float(lo), float(hi))


def _amplitudes(value: tuple[float, float], info: ValidationInfo) -> tuple[float, float]:
    if value[0] < 0:
        raise ValueError(f"{info.field_name} low end must be >= 0 (an amplitude), got {value[0]}")
    return value


# (low, high) with low < high; an amplitude range also has low >= 0 (finite: Float refuses inf and NaN)
Range = Annotated[tuple[Float, Float], AfterValidator(_ordered)]
AmplitudeRange = Annotated[tuple[Float, Float], AfterValidator(_ordered), AfterValidator(_amplitudes)]


def first_error(exc: ValidationError) -> str:
    """The first thing a schema refused, as `dotted.field: what is wrong`."""
    e = exc.errors()[0]
    return f"{'.'.join(map(str, e['loc']))}: {e['msg']}"


class Schema(BaseModel):
    """Base of every schema: immutable, no unknown keys, no inf or NaN in any number."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


MAX_STEPS_PER_PERIOD = 10_000_000  # beyond this one trajectory's period alone takes minutes


def whole_steps(period_s: float, dt_s: float, samples_per_period: int, name: str) -> int:
    """Steps of dt_s in one period [-]; ValueError unless they are whole and the recorded samples divide them."""
    steps = period_s / dt_s
    if not math.isfinite(steps) or steps < 1 or abs(steps - round(steps)) > 1e-6 * steps:
        hint = f"; try {name} = {period_s / max(1, round(steps)):.6g}" if math.isfinite(steps) else ""
        raise ValueError(
            f"{name} ({dt_s:g} s) must divide the period 1/f0 = {period_s:g} s into whole steps (got {steps:.6g}){hint}"
        )
    steps = round(steps)
    if steps > MAX_STEPS_PER_PERIOD:
        raise ValueError(
            f"{name} ({dt_s:g} s) gives {steps} steps per period of {period_s:g} s, more than "
            f"{MAX_STEPS_PER_PERIOD:.0e}: raise the step or grid.f0_hz"
        )
    if steps % samples_per_period:
        raise ValueError(
            f"solver.record_samples_per_period ({samples_per_period}) must divide the {steps} steps per period "
            f"of {name} ({dt_s:g} s): choose a step that gives a multiple of {samples_per_period} steps per period"
        )
    return steps


# --------------------------------------------------------------------------------------------- grid
class FrequencyGrid(Schema):
    """The harmonic grid {0, f0, 2 f0, ..., H f0} shared by excitation, spectra and references."""

    f0_hz: Float = Field(gt=0, description="base frequency f0 [Hz]; every signal is periodic in 1/f0")
    harmonics: Int = Field(ge=1, le=200, description="number of harmonics H above DC [-]")
    include_dc: Bool = Field(True, description="whether the DC bin may carry an input component")

    @property
    def period_s(self) -> float:
        return 1.0 / self.f0_hz

    @property
    def n_features(self) -> int:
        """Length of the packed vector [DC, Re1, Im1, ..., ReH, ImH]."""
        return 2 * self.harmonics + 1

    @property
    def bins(self) -> list[int]:
        """Harmonic indices that may be active input components."""
        return ([0] if self.include_dc else []) + list(range(1, self.harmonics + 1))

    def bin_of(self, freq_hz: float) -> int:
        """Harmonic index of a frequency; ValueError naming the nearest bins if it is off the grid."""
        k = freq_hz / self.f0_hz
        kr = round(k)
        if abs(k - kr) > 1e-9 * max(1.0, abs(k)) or kr < 0 or kr > self.harmonics:
            lo = max(0, math.floor(k))
            raise ValueError(
                f"frequency {freq_hz} Hz is not on the grid of f0 = {self.f0_hz} Hz with {self.harmonics} "
                f"harmonics: it would need bin k = {k:.6g}; nearest bins are {lo * self.f0_hz:g} Hz and "
                f"{(lo + 1) * self.f0_hz:g} Hz (allowed 0..{self.harmonics * self.f0_hz:g} Hz)"
            )
        return int(kr)


# ------------------------------------------------------------------------------------------- plants
_PLANT_TABLES = tomllib.loads((resources.files(__package__) / "plant_parameters.toml").read_text(encoding="utf-8"))


def _parameter_fields(plant: str) -> dict[str, Any]:
    """The fields of a built-in plant's physical parameters, from its table in plant_parameters.toml.

    Parameters
    ----------
    plant : the table's name, "friction" or "eha"

    Returns
    -------
    dict
        name -> (type, Field) for `pydantic.create_model`: the default, the bound and a description
        that names the parameter's SI unit.
    """
    bounds = {"> 0": {"gt": 0}, ">= 0": {"ge": 0}}
    fields: dict[str, Any] = {}
    for name, row in _PLANT_TABLES[plant].items():
        description = f"{row['meaning']} {name} [{row['unit']}]"
        fields[name] = (Float, Field(float(row["default"]), **bounds[row["bound"]], description=description))
    return fields


FrictionParameters = create_model(
    "FrictionParameters", __base__=Schema, kind=(Literal["friction"], "friction"), **_parameter_fields("friction")
)
EHAParameters = create_model("EHAParameters", __base__=Schema, kind=(Literal["eha"], "eha"), **_parameter_fields("eha"))


class FrictionPlant(FrictionParameters):
    """DC-motor load with Coulomb + Stribeck + viscous friction (paper eqs. DC1-DC2, Table 1).

    Its parameters (a1, a2, alpha1..3, beta1..3) are the table `[friction]` of plant_parameters.toml.
    """


class EHAPlant(EHAParameters):
    """Electrohydraulic actuator (paper eqs. EH1-spool2, Table 2).

    Its physical parameters (m_p, b_p, ..., P_s, P_r) are the table `[eha]` of plant_parameters.toml.
    """

    orifice_law: Literal["clipped", "signed"] = Field(
        "clipped",
        description="'clipped': the paper's law, sqrt of max(arg, 0); "
        "'signed': sign(arg) sqrt(|arg|), i.e. reverse flow when a pressure leaves [P_r, P_s]",
    )

    @model_validator(mode="after")
    def _pressures(self) -> EHAPlant:
        if self.P_s <= self.P_r:
            raise ValueError(f"P_s ({self.P_s:g} Pa) must exceed P_r ({self.P_r:g} Pa): raise P_s or lower P_r")
        return self

    @property
    def stroke_m(self) -> float:
        """Half-stroke at which one chamber volume reaches zero [m]."""
        return self.V0 / self.A_p


class PythonPlant(Schema):
    """Your own simulator: a class implementing the batched plant protocol (harmonicff.plants.BatchedPlant).

    `target` is "package.module:ClassName", importable where harmonicff runs (and on dask workers); the
    class is called with `params` as keyword arguments. harmonicff cannot hash your code: bump `version`
    when the class changes, so cached artifacts are not reused for a different plant.
    """

    kind: Literal["python"] = "python"
    target: str = Field(description="'package.module:ClassName' of the plant class")
    params: dict[str, Bool | Int | Float | str] = Field(default_factory=dict, description="constructor arguments")
    version: str = Field("1", description="bump when the plant's code changes (part of every artifact key)")
    # True only for a plant read from a recipe file the user named (recipes.load_recipe): harmonicff
    # imports `target` only then, never for a plant recorded in a store manifest or a rig folder.
    _user_named: bool = PrivateAttr(False)

    @field_validator("target")
    @classmethod
    def _target(cls, v: str) -> str:
        mod, sep, name = v.partition(":")
        if not sep or not mod or not name.isidentifier():
            raise ValueError(f"target must look like 'package.module:ClassName', got {v!r}")
        return v


class RigPlant(Schema):
    """A physical test rig: no simulator. Its data come in through `harmonicff import`.

    simulate, validate and refine need a simulator and refuse this kind; excite, import, spectra,
    fit-surrogate, fit-generator and export work on it. The units are those the learning stages and
    reports use (recordings in other units are converted at import, e.g. deg -> rad, mm -> m).
    """

    kind: Literal["rig"] = "rig"
    label: str = Field("rig", description="what the rig is, for reports")
    input_unit: str = Field(description="unit of the rig's input u, e.g. 'V' or 'A'")
    output_unit: str = Field(description="SI unit of the measured output y, e.g. 'rad' or 'm'")
    display_unit: str = Field("", description="unit of reports, e.g. 'deg' or 'mm' [default: output_unit]")
    display_scale: Float = Field(
        1.0,
        gt=0,
        description="y[display] = y[SI] * display_scale; left out, it follows from output_unit and display_unit "
        "(rad -> deg: 180 / pi); given, it must be that factor within 0.1 %",
    )
    settle_s: Float = Field(gt=0, description="time to wait after the input starts before recording [s]")

    @model_validator(mode="before")
    @classmethod
    def _derived_display_scale(cls, data: Any) -> Any:
        """display_scale, when left out, follows from the units (rad -> deg: 180 / pi); before, it stayed
        1 whatever display_unit said, and every report showed SI values under the display unit's name."""
        if isinstance(data, dict) and "display_scale" not in data:
            out, shown = data.get("output_unit"), data.get("display_unit") or data.get("output_unit")
            if isinstance(out, str) and isinstance(shown, str):
                scale = display_scale_between(out, shown)
                if scale is not None:
                    data = {**data, "display_scale": scale}
        return data

    @field_validator("input_unit", "output_unit", "display_unit")
    @classmethod
    def _unit(cls, v: str, info) -> str:
        if v not in UNITS and not (info.field_name == "display_unit" and v == ""):
            raise ValueError(f"{info.field_name} {v!r:.40} is not a unit harmonicff knows; use one of {known()}")
        if info.field_name == "output_unit" and UNITS[v].to_si != 1.0:
            raise ValueError(f"output_unit must be an SI unit (rad, m, ...), got {v!r}; set display_unit for reports")
        return v

    @model_validator(mode="after")
    def _display(self) -> RigPlant:
        check_display(self.output_unit, self.display_unit, self.display_scale)
        return self


Plant = Annotated[FrictionPlant | EHAPlant | PythonPlant | RigPlant, Field(discriminator="kind")]


# --------------------------------------------------------------------------------------- excitation
class Excitation(Schema):
    """Multisine design: every combination of active grid components, each filled by Latin Hypercube."""

    min_components: Int = Field(1, ge=1, description="fewest active components per signal [-]")
    max_components: Int = Field(3, ge=1, description="most active components per signal [-]")
    dc_amplitude: Range = Field((0.0, 0.1), description="DC value range [input unit]")
    ac_amplitude: AmplitudeRange = Field((0.0, 0.35), description="sine amplitude range [input unit]")
    phase: Range = Field((0.0, TWO_PI), description="phase range [rad]")
    samples: Int = Field(1000, ge=1, description="total number of signals, spread evenly over combinations")
    seed: Int = Field(0, ge=0, description="seed of the Latin Hypercube; same seed, same design")

    @model_validator(mode="after")
    def _counts(self) -> Excitation:
        if self.min_components > self.max_components:
            raise ValueError(f"min_components ({self.min_components}) exceeds max_components ({self.max_components})")
        return self


# ------------------------------------------------------------------------------------------- solver
class Solver(Schema):
    """Fixed-step RK4 to periodic steady state, then whole periods recorded."""

    dt_s: Float = Field(gt=0, description="integration step [s]; must divide the period 1/f0")
    dtype: Literal["float64", "float32"] = Field("float64", description="floating-point precision")
    settle_tol: Float = Field(gt=0, description="max period-to-period change of y to call it settled [SI]")
    min_settle_periods: Int = Field(1, ge=1, description="periods always run before checking [-]")
    max_settle_periods: Int = Field(20, ge=1, description="periods after which a trajectory is flagged [-]")
    record_periods: Int = Field(1, ge=1, description="whole periods recorded after settling [-]")
    record_samples_per_period: Int = Field(
        200, ge=4, description="samples stored per period; must divide the steps per period [-]"
    )
    chunk_size: Int = Field(
        4096, ge=1, description="trajectories integrated together (the refilled pool) and rows per zarr chunk [-]"
    )
    block_chunks: Int = Field(
        8,
        ge=1,
        description="zarr chunks one pool works through before it drains: the unit of resume and of "
        "dask tasks; larger blocks waste less time on slow-settling stragglers [-]",
    )
    device: str = Field("cpu", description="torch device: 'cpu' or 'cuda[:n]'")
    backend: Literal["eager", "compile"] = Field(
        "eager",
        description="'compile': torch.compile of 2 fused RK4 steps on the state's components that synthesise a "
        "multisine input in the kernel (one compile per process, cached on disk; much faster than eager for the EHA: "
        "docs/results/bench.md)",
    )
    presettle_factor: Int = Field(
        1,
        ge=1,
        description="run each trajectory first at the step presettle_factor * dt_s until it settles to "
        "presettle_tol, then at dt_s (what is recorded); 1 = off. Must divide the steps per period and keep "
        "the coarse step RK4-stable [-]",
    )
    presettle_tol: Float | None = Field(
        None, gt=0, description="the coarse phase's period-to-period tolerance [SI]; default settle_tol"
    )

    @field_validator("device")
    @classmethod
    def _device(cls, v: str) -> str:
        if not (v == "cpu" or v == "cuda" or v.startswith("cuda:")):
            raise ValueError(f"device must be 'cpu' or 'cuda[:n]', got {v!r}")
        return v

    @model_validator(mode="after")
    def _periods(self) -> Solver:
        if self.min_settle_periods > self.max_settle_periods:
            raise ValueError("min_settle_periods exceeds max_settle_periods")
        return self


# ------------------------------------------------------------------------------------------ network
class Network(Schema):
    """A multilayer perceptron and how to train it."""

    hidden: list[Int] = Field(description="widths of the hidden layers ([] = linear) [-]")
    activation: Literal["relu", "tanh", "gelu", "silu"] = "relu"
    epochs: Int = Field(
        100,
        ge=0,
        description="maximum number of epochs (0: only for a surrogate fine-tuned from a prior, whose weights "
        "are then kept as they are) [-]",
    )
    batch_size: Int = Field(1024, ge=1, description="minibatch size [-]")
    lr: Float = Field(1e-3, gt=0, description="peak learning rate [-]")
    lr_schedule: Literal["constant", "step", "onecycle", "cosine"] = Field(
        "onecycle", description="'step' halves at the midpoint (paper's EHA surrogate)"
    )
    weight_decay: Float = Field(0.0, ge=0, description="Adam(W) weight decay [-]")
    patience: Int = Field(30, ge=1, description="epochs without validation improvement before stopping [-]")
    val_fraction: Float = Field(0.1, gt=0, lt=0.5, description="held-out validation share [-]")
    linear_part: Bool = Field(
        True, description="surrogate only: fit the best linear approximation first, the MLP learns the rest"
    )
    augment_time_shift: Bool = Field(
        True, description="surrogate only: random time shifts of each batch (exact for time-invariant plants)"
    )
    test_fraction: Float = Field(0.1, ge=0, lt=0.5, description="held-out test share [-]")
    seed: Int = Field(0, ge=0)
    members: Int = Field(
        1,
        ge=1,
        le=16,
        description="surrogate only: networks trained from seeds seed, seed + 1, ... on the same split; F is "
        "their mean (an ensemble: its errors where the data are thin average out) [-]",
    )

    @model_serializer(mode="wrap")
    def _members_only_when_several(self, handler: SerializerFunctionWrapHandler) -> dict:
        # one member dumps without the field: a recipe without an ensemble keys as if the field did not
        # exist, so its cached artifacts stay hits
        d = handler(self)
        if self.members == 1:
            d.pop("members", None)
        return d

    @field_validator("hidden")
    @classmethod
    def _hidden(cls, v: list[int]) -> list[int]:
        if any(w < 1 for w in v):
            raise ValueError(f"hidden must list positive layer widths ([] for a linear map), got {v}")
        return v


class ReferenceClass(Schema):
    """The class of references the generator is trained on (Latin Hypercube over it)."""

    fundamental: Int = Field(1, ge=1, description="harmonic index of the fundamental [-]")
    amplitude: AmplitudeRange = Field(description="fundamental amplitude range [output unit, SI]")
    phase: Range = Field((0.0, TWO_PI), description="phase range [rad]")
    extra_harmonics: list[Int] = Field(
        default_factory=list, description="harmonic indices (0 = DC) that may join the fundamental"
    )
    max_extra: Int = Field(0, ge=0, description="most extra harmonics per reference [-]")
    extra_decay: Float = Field(
        1.0, gt=0, le=1.0, description="extra harmonic n has amplitude U(0, extra_decay * A1 * f1 / f_n)"
    )
    dc_amplitude: tuple[Float, Float] = Field((0.0, 0.0), description="DC range if 0 is an extra [SI]")
    samples: Int = Field(10000, ge=10, description="number of training references [-]")
    seed: Int = Field(1, ge=0)


class Generator(Schema):
    """Generator G: reference spectrum -> input spectrum, trained through the frozen surrogate."""

    network: Network
    references: ReferenceClass
    max_components: Int = Field(3, ge=1, description="N: most active input components [-]")
    bin_weights: dict[int, Annotated[Float, Field(ge=0)]] = Field(
        default_factory=dict, description="J_FF weight per harmonic index (default 1) [-]"
    )
    peak_input_limit: Float | None = Field(None, gt=0, description="actuator limit on peak |u| [input unit]")
    free_epochs_fraction: Float = Field(
        0.5,
        ge=0,
        lt=1,
        description="share of epochs trained with envelope clipping only, before the component "
        "selection is switched on (so G first finds every bin it needs, then learns to do with N) [-]",
    )

    @field_validator("network")
    @classmethod
    def _one_generator(cls, v: Network) -> Network:
        if v.members != 1:
            raise ValueError(f"members = {v.members}: only the surrogate can be an ensemble; remove it here")
        if v.epochs == 0:
            raise ValueError("epochs = 0 trains nothing: G has no prior to keep; give epochs >= 1")
        return v


class Validation(Schema):
    """How validate plays an input on the physics plant."""

    settle_periods: Int = Field(10, ge=1, description="periods simulated before measuring [-]")
    measure_periods: Int = Field(1, ge=1, description="periods over which errors are measured [-]")
    dt_s: Float | None = Field(None, gt=0, description="step for validation (default: the solver's) [s]")
    validation_references: Int = Field(
        200, ge=0, description="references from the class played on the plant for the MSE [-]"
    )
    polish: Bool = Field(
        True,
        description="choose the component set and its coefficients by J_FF through the surrogate "
        "(Levenberg-Marquardt from G's output); the report shows G alone beside it",
    )
    polish_iterations: Int = Field(25, ge=1, description="Levenberg-Marquardt iterations of the polish [-]")


# ------------------------------------------------------------------------------------------- recipe
class Campaign(Schema):
    """A sequential experiment campaign on a rig (`harmonicff acquire --budget`): a space-filling start,
    then rounds of fit -> propose -> play -> add until the rig-time budget is spent or the surrogate's
    error on each new round (measured before it is trained on) stops improving."""

    budget_s: Float = Field(gt=0, description="rig time the campaign may use: settling, transitions, recording [s]")
    rounds: Int = Field(
        5,
        ge=1,
        le=100,
        description="rounds planned, the space-filling start included, plus a top-up of what is left [-]",
    )
    start_fraction: Float = Field(0.3, gt=0, le=1, description="share of the budget for the space-filling start [-]")
    record_periods: Int = Field(2, ge=2, le=100, description="periods the rig logs per signal (>= 2: drift, SNR) [-]")
    ensemble: Int = Field(3, ge=2, le=16, description="surrogates whose disagreement scores the candidates [-]")
    ensemble_epochs: Int | None = Field(
        300, ge=1, description="epochs of each round's ensemble (None: the recipe's surrogate epochs) [-]"
    )
    candidates: Int = Field(4, ge=1, le=64, description="candidates per class reference, G's input the first [-]")
    polish_proposals: Bool = Field(
        False,
        description="centre the candidates on G's input polished through F, the input validate plays, when the "
        "recipe's validation polishes (else on G's own output) [-]",
    )
    reference_pool: Int = Field(
        1,
        ge=1,
        le=64,
        description="class references drawn per targeted signal; those played are drawn from them with "
        "probability proportional to the ensemble's disagreement on G's input (1: every one drawn is played) [-]",
    )
    reference_density: Literal["uniform", "arcsine"] = Field(
        "uniform",
        description="how a round draws the class references it targets: 'uniform', the class's own Latin "
        "Hypercube; 'arcsine', each amplitude coordinate of it through the arcsine (Chebyshev) law, so the "
        "class's edges (its largest references, each extra harmonic at its bound), where its worst error is "
        "decided and the data is thinnest, are drawn more often [-]",
    )
    perturbation: Float = Field(
        0.15, ge=0, le=1, description="candidate perturbation around G's input, share of its bin rms [-]"
    )
    explore_fraction: Float = Field(
        0.2, ge=0, le=1, description="share of each round drawn space-filling from the recipe's excitation [-]"
    )
    stop_improvement: Float = Field(
        0.0, ge=0, lt=1, description="stop once a round improves the new-data error by less than this share [-]"
    )
    prior_samples: Int = Field(0, ge=0, description="signals simulated on the prior model to pre-train on (0: none)")
    prior_epochs: Int = Field(200, ge=1, description="epochs of the prior's pre-training [-]")
    prior_batch_size: Int = Field(512, ge=1, description="minibatch of the prior's pre-training [-]")
    prior_members: Int = Field(
        1,
        ge=1,
        le=16,
        description="networks the prior pre-trains, each from its own seed; member k of every ensemble "
        "fine-tuned from the prior (a round's, the final surrogate's) starts from prior member k, so the "
        "ensemble's members differ as they would without a prior (1: every member starts from one) [-]",
    )
    prior_params: dict[str, Float] = Field(
        default_factory=dict, description="the prior model: the recipe's plant with these parameters [SI]"
    )
    fine_tune_lr: Float | None = Field(
        None,
        gt=0,
        description="learning rate of the final surrogate fine-tuned from the prior (None: the recipe's "
        "surrogate lr, as for a fresh network); lower keeps more of what the prior knew where the rounds are "
        "thin. The rounds do not depend on it: set on a campaign already played, only the final fit runs [1/step]",
    )
    fine_tune_epochs: Int | None = Field(
        None,
        ge=0,
        description="epochs of the final surrogate's fine-tune from the prior (None: the recipe's surrogate "
        "epochs; 0: the prior's network kept as it is, measured on the campaign's recordings, its envelope "
        "theirs). The rounds do not depend on it: set on a campaign already played, only the final fit runs [-]",
    )
    calibrate_prior: Bool = Field(
        False,
        description="fit the prior's parameters (the names in prior_params, each within 2x of its value) to "
        "round 0's recordings and pre-train the prior again on the fitted model before round 1 proposes "
        "(calibration.calibrate_plant) [-]",
    )
    rough_prior_samples: Int | None = Field(
        None,
        ge=1,
        description="with calibrate_prior: signals simulated on the rough model for the prior that proposes "
        "round 0 only (the calibrated prior, of prior_samples, replaces it before round 1), so a large "
        "calibrated prior need not pay for a rough one of its size (None: prior_samples; ignored without "
        "calibrate_prior) [-]",
    )
    rough_prior_epochs: Int | None = Field(
        None,
        ge=1,
        description="with calibrate_prior: epochs of that rough prior's pre-training (None: prior_epochs; "
        "ignored without calibrate_prior) [-]",
    )
    seed: Int = Field(0, ge=0, description="seed of the campaign's draws; same seed, same proposals")


class Recipe(Schema):
    """One `stages/*.toml` file after its scale and CLI overrides are applied."""

    name: str = Field(description="case-study label used for store look-ups, e.g. 'friction'")
    plant: Plant
    grid: FrequencyGrid
    excitation: Excitation
    solver: Solver
    surrogate: Network
    generator: Generator
    validation: Validation = Validation()
    # The recipe file's [campaign] table: what `acquire --budget` plans with where its flags say nothing.
    # A campaign's folder and keys record the whole plan it ran, so the table is left out of the recipe's
    # dump (and so of every stage's key): no artifact depends on a default, only on the plan.
    campaign: dict[str, Any] = Field(
        default_factory=dict,
        exclude=True,
        description="defaults of the campaign plan (any Campaign setting but the budget and the prior)",
    )

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        # the label `--plant` finds artifacts by and `ls` shows: a blank one is found by no --plant
        if not v.strip():
            raise ValueError("name must be a non-empty label, e.g. 'my_motor' (--plant finds artifacts by it)")
        return v

    @field_validator("campaign")
    @classmethod
    def _campaign_defaults(cls, v: dict) -> dict:
        per_run = sorted(set(v) & {"budget_s", "prior_params", "prior_samples"})
        if per_run:
            raise ValueError(
                f"{', '.join(per_run)} belong to one campaign (acquire --budget, --prior-param, --prior-samples), "
                "not to the recipe: remove them from [campaign]"
            )
        try:
            Campaign(budget_s=1.0, **v)
        except ValidationError as exc:
            raise ValueError(first_error(exc)) from None
        return v

    @model_validator(mode="after")
    def _cross(self) -> Recipe:
        # Only checks that need no plant: the RK4 step limits need the plant's linearisation and are
        # checked where a recipe is loaded from the user's file (recipes.check_step_limits), so
        # validating a stored recipe never builds (or imports) a plant.
        n_bins = len(self.grid.bins)
        if self.excitation.max_components > n_bins:
            raise ValueError(
                f"excitation.max_components ({self.excitation.max_components}) exceeds the {n_bins} "
                f"grid bins: lower it or widen grid.harmonics"
            )
        if self.generator.max_components > n_bins:
            raise ValueError(
                f"generator.max_components ({self.generator.max_components}) exceeds the {n_bins} grid bins"
            )
        spp = self.solver.record_samples_per_period
        steps = whole_steps(self.grid.period_s, self.solver.dt_s, spp, "solver.dt_s")
        if spp < 2 * self.grid.harmonics + 2:
            raise ValueError(
                "solver.record_samples_per_period must exceed twice grid.harmonics (Nyquist) so every "
                "grid bin is resolved"
            )
        if self.validation.dt_s is not None:
            whole_steps(self.grid.period_s, self.validation.dt_s, spp, "validation.dt_s")
        c = self.solver.presettle_factor
        if steps % c:
            ok = [d for d in range(2, min(steps, 50) + 1) if steps % d == 0]
            raise ValueError(
                f"solver.presettle_factor ({c}) must divide the {steps} steps per period so a coarse period "
                f"has whole steps; use 1 (off) or one of {ok}"
            )
        for k in self.generator.bin_weights:
            if not 0 <= k <= self.grid.harmonics:
                raise ValueError(f"generator.bin_weights names harmonic {k}, outside 0..{self.grid.harmonics}")
        refs = self.generator.references
        for k in [refs.fundamental, *refs.extra_harmonics]:
            if not 0 <= k <= self.grid.harmonics:
                raise ValueError(f"generator.references names harmonic {k}, outside 0..{self.grid.harmonics}")
        return self

    @property
    def steps_per_period(self) -> int:
        return round(self.grid.period_s / self.solver.dt_s)


SCHEMAS: dict[str, type[BaseModel]] = {
    "recipe": Recipe,
    "grid": FrequencyGrid,
    "friction": FrictionPlant,
    "eha": EHAPlant,
    "python-plant": PythonPlant,
    "rig": RigPlant,
    "excitation": Excitation,
    "solver": Solver,
    "network": Network,
    "generator": Generator,
    "references": ReferenceClass,
    "validation": Validation,
    "campaign": Campaign,
}
