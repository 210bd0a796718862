"""What each stage reports: typed metrics, stored as the manifest's `metrics` and printed by the CLI.

The figures a table or a caller reads are declared fields, with the unit of an error or an MSE in a
`unit` field (errors in `unit`, MSEs in `unit`²) instead of in the key's name. A stage may add detail
figures beyond the declared ones (per-fault counts, per-bin lists, data lineage); they are kept as
given (`extra="allow"`), so a manifest holds everything a stage measured.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, field_validator, model_serializer, model_validator

# what refine's trials can match (refine --match): every bin of the grid, or the input's own bins
REFINE_MATCHES = ("input-bins", "grid")


class StageMetrics(BaseModel):
    """Base of every stage's metrics."""

    model_config = ConfigDict(extra="allow")

    def headline(self) -> str:
        """The one line the CLI prints after the stage."""
        return ""


def _g(x: float | None, unit: str = "") -> str:
    return "n/a" if x is None else f"{x:.3g}{unit}"


class SimulateMetrics(StageMetrics):
    """How the signals settled: counts of signals, and the settling time over those that converged."""

    signals: int
    converged: int
    not_converged: int  # still changing after the solver's allowance of periods
    diverged: int
    flagged: int  # not usable for training: not converged or diverged

    # settling time of the converged signals
    settle_periods_median: float  # [periods]
    settle_periods_max: int  # [periods]
    settle_s_median: float  # [s]

    def headline(self) -> str:
        return f"{self.signals} signals, {self.flagged} flagged"


class ImportMetrics(StageMetrics):
    """What a recording folder held and what of it is usable: counts of signals unless named otherwise."""

    signals: int
    usable: int
    periods: int  # whole periods of each recording analysed [-]
    sample_rate_hz: float  # the recordings' rate [Hz]
    samples_per_period: int  # after resampling onto the grid's period [-]
    resampled: bool

    # signals not used, and why
    drifting: int  # still drifting between the first and the last period analysed
    rig_unsettled: int = 0  # the rig reported it did not see the signal settle
    rejected_missing: int  # a run of missing samples longer than the longest one filled
    rejected_clipped: int  # the input or the output sits at its range
    rejected_short: int  # the recording holds fewer whole periods than asked for
    rig_seconds: float | None = None  # rig time the recordings took, when harmonicff drove the rig [s]
    # the recorded input over design.csv's at the excited harmonics, median [-] (None: no design.csv), and
    # whether it is off enough to be reported (importing.INPUT_GAIN_REPORTED)
    input_gain: float | None = None
    input_gain_off: bool = False

    # detail: what the checks found and what the recordings were (the defaults: a manifest from before)
    native_samples_per_period: float | None = None  # at the recordings' own rate [-]
    filled_samples: int = 0  # missing samples filled by the spline, in the usable recordings
    recordings_with_filled_samples: int = 0
    clipped_u: int = 0  # samples at the input's or output's range [-]
    clipped_y: int = 0
    drift_max: float | None = None  # change between the first and last period analysed [-, relative]
    drift_median: float | None = None
    recorded_before_settle_s: int = 0  # recordings analysed from before the settling time
    settled_by_rig: bool = False
    snr_db_y_median: float | None = None  # estimated from the spread between periods [dB]
    snr_db_y_p05: float | None = None
    snr_db_u_median: float | None = None
    snr_db_bin_y_median: list[float | None] = []  # per grid bin [dB]
    units: dict[str, str] = {}  # the recordings' units, "u" and "y"
    ignored_files: int = 0
    source: str = ""  # the folder the recordings came from

    def headline(self) -> str:
        rig = "" if self.rig_seconds is None else f", {self.rig_seconds / 3600:.3g} h of rig time"
        return f"{self.usable} usable / {self.signals} recordings{rig}"


class CalibrationRecord(BaseModel):
    """What `CampaignMetrics.calibration` holds: the prior's parameters fitted to round 0 (params, from
    start [SI], each > 0), the misfit before and after and the recordings' noise alone [unit], how many
    recordings, evaluations and seconds, and the parameters left at a bound."""

    model_config = ConfigDict(extra="forbid")

    params: dict[str, float]
    start: dict[str, float]
    rms_start: float
    rms_fitted: float
    rms_noise: float | None = None
    signals: int
    evaluations: int
    seconds: float
    at_bound: list[str]

    @model_validator(mode="after")
    def _one_set_of_parameters(self) -> CalibrationRecord:
        if set(self.params) != set(self.start) or not set(self.at_bound) <= set(self.params):
            raise ValueError("params, start and at_bound must name the same parameters")
        if not all(v > 0 for v in self.start.values()):
            raise ValueError("every start value must be > 0")
        return self


def calibration_line(cal: dict, unit: str) -> str:
    """A campaign's calibration (`CampaignMetrics.calibration`) in a line: each parameter as a factor of
    its rough value, the misfit before and after [unit], and any parameter the fit left at its bound."""
    moved = ", ".join(f"{n} x{v / cal['start'][n]:.3g}" for n, v in sorted(cal["params"].items()))
    noise = f" (their noise alone {cal['rms_noise']:.3g})" if cal.get("rms_noise") is not None else ""
    line = (
        f"{moved} of the rough values; misfit {cal['rms_start']:.3g} -> {cal['rms_fitted']:.3g} {unit} rms on "
        f"{cal['signals']} of round 0's recordings{noise}"
    )
    return line + (f"; at its bound: {', '.join(cal['at_bound'])}" if cal["at_bound"] else "")


class CampaignMetrics(StageMetrics):
    """A campaign's data so far: rounds, signals, rig seconds and the surrogate's error on each new round."""

    unit: str  # the plant's report unit: new_data_mse is in unit²
    rounds: int
    signals: int
    usable: int
    rig_seconds: float  # the rig's clock over every round: settling, transitions and recording [s]
    rig_seconds_per_signal_median: float | None
    rig_seconds_per_signal_p90: float | None
    rig_seconds_per_signal_max: float | None
    new_data_mse: list[float | None]  # per round: the earlier rounds' ensemble on it, before training on it
    round_signals: list[int]
    round_rig_seconds: list[float]
    # calibrate_prior: the prior's parameters fitted to round 0 (params, start [SI]; rms_start, rms_fitted
    # [unit]: the model's output spectra against the recorded, before and after; rms_noise [unit]: what
    # the recordings' noise alone leaves; evaluations, seconds)
    calibration: dict | None = None

    @field_validator("calibration")
    @classmethod
    def _a_calibration_record(cls, cal: dict | None) -> dict | None:
        # kept a dict (what callers and calibration_line read), checked as the record a stage writes: strictly,
        # as the campaign stage writes it, so text where a figure belongs is refused, not coerced
        return None if cal is None else CalibrationRecord.model_validate(cal, strict=True).model_dump()

    def headline(self) -> str:
        return (
            f"{self.usable} usable / {self.signals} recordings in {self.rounds} round(s), "
            f"{self.rig_seconds / 3600:.3g} h of rig time"
        )


class SpectraMetrics(StageMetrics):
    samples: int
    usable: int
    excluded: int
    offgrid_energy_y_median: float | None
    offgrid_energy_y_p99: float | None
    offgrid_energy_y_max: float | None

    def headline(self) -> str:
        return f"{self.usable} usable / {self.samples} samples"


class TrainedMetrics(StageMetrics):
    """What a learning stage reports of its training run (`training.TrainResult.figures`)."""

    unit: str  # the plant's report unit (deg, mm): MSEs are in unit²
    epochs_run: int
    best_epoch: int
    train_seconds: float

    def mse(self, x: float | None) -> str:
        """An MSE of these metrics as the headlines print it, with its unit²."""
        return _g(x, f" {self.unit}²")


class SurrogateMetrics(TrainedMetrics):
    """MSEs over the packed features in `unit`²."""

    train_mse: float | None
    val_mse: float | None
    test_mse: float | None
    linear_only_test_mse: float | None  # the network's linear part alone, on the test split
    # the test signals one by one: the median signal's MSE [unit²], and the share of the test split's
    # summed error that its worst tenth of signals holds [-] (near 1: a few signals make test_mse)
    test_mse_median_signal: float | None = None
    test_worst_tenth_share: float | None = None

    # signals: those used and those the spectra excluded; the split of those used
    signals_used: int
    excluded: int
    train: int
    val: int
    test: int

    def headline(self) -> str:
        return (
            f"MSE train {self.mse(self.train_mse)}, val {self.mse(self.val_mse)}, test {self.mse(self.test_mse)} "
            f"(median test signal {self.mse(self.test_mse_median_signal)}, linear part alone "
            f"{self.mse(self.linear_only_test_mse)}); {self.signals_used} signals"
        )


class GeneratorMetrics(TrainedMetrics):
    """J_FF through the surrogate: the MSE of F(G(y_r)) against y_r in `unit`²."""

    train_mse: float
    val_mse: float
    references: int
    val_references: int
    # the class's largest output amplitude over the largest in the surrogate's data [-] (None: a surrogate
    # from before it was recorded), and what training warned of
    reference_coverage: float | None = None
    warnings: list[str] = []

    def headline(self) -> str:
        return f"MSE train {self.mse(self.train_mse)}, val {self.mse(self.val_mse)}; {self.references} references"


class DataLineage(BaseModel):
    """Where a validated generator's training data came from (`pipeline.common.data_lineage`): the lineage
    root's stage and key, its data-quality figures (`pipeline.common.DATA_KEYS`, those it has), and for
    recordings the folder they were read from."""

    model_config = ConfigDict(extra="forbid")

    source: str
    key: str
    signals: int | None = None
    usable: int | None = None
    flagged: int | None = None
    periods: int | None = None
    resampled: bool | None = None
    filled_samples: int | None = None
    rejected_missing: int | None = None
    rejected_clipped: int | None = None
    rejected_short: int | None = None
    drifting: int | None = None
    snr_db_y_median: float | None = None  # [dB]
    snr_db_y_p05: float | None = None
    snr_db_u_median: float | None = None
    rig_seconds: float | None = None  # [s]
    recordings: str | None = None

    @model_serializer(mode="wrap")
    def _figures_it_has(self, handler) -> dict:
        # a root has only some of the figures: the manifest lists those, as data_lineage gave them
        return {k: v for k, v in handler(self).items() if v is not None}


class ClassErrors(StageMetrics):
    """Tracking over validation references of the training class, played on the plant: MSEs in `unit`²."""

    unit: str
    # over every reference's measured window, and over every reference's harmonic coefficients
    time_mse: float
    freq_mse: float
    references: int
    # periods played before the measured window (validation.settle_periods, and on while an output still
    # changed), the largest change of an output between its last two periods [unit], and how many of the
    # references still change by solver.settle_tol or more there: their MSEs are not of a steady state
    settle_periods_played: int | None = None
    steady_state_change_max: float | None = None
    unsettled: int = 0


class TrackingErrors(StageMetrics):
    """How one input tracked one reference on the plant after steady state, errors in `unit`: what
    validate and refine both measure, so a table or a script reads them the same way from either."""

    reference: str
    unit: str
    max_abs_error: float  # against the reference's part on the grid
    rms_error: float
    max_error_at_input_bins: float  # the error's largest harmonic amplitude at the bins the input uses

    def headline(self) -> str:
        return f"{self.reference}: max |e| {self.max_abs_error:.4g} {self.unit}, RMS {self.rms_error:.4g} {self.unit}"


class ValidateMetrics(TrackingErrors):
    """Tracking of one reference after steady state, errors in `unit`."""

    input: str  # what was played: G's input, polished through F, or a refined one
    max_abs_error_full_reference: float  # against the whole reference, its content off the grid included
    steady_state_change: float | None = None  # largest change between the last two periods played
    # how far the measured output may still be from its steady state, from its changes' decay [unit]
    # (`playback.transient_left`; None in a manifest from before it)
    transient_left: float | None = None
    settle_periods_played: int | None = None  # before the measured window: at least validation.settle_periods

    # G's own input, before any polish, on the plant [unit]
    network_max_abs_error: float
    network_max_error_at_input_bins: float

    input_components: int  # harmonics of the input with non-zero amplitude [-]
    warnings: list[str]
    outside_training_class: bool

    # the analytic regulator-equation input c(v) truncated to the grid, where the plant kind has one [unit]
    analytic_max_abs_error: float | None = None
    analytic_rms_error: float | None = None
    validation_references: ClassErrors | None = None
    data: DataLineage | None = None  # None: a manifest from before it
    # the polished input's component bins and its J_FF through F, keyed jff_<unit>2 (empty: not polished)
    polish: dict[str, float | list[int]] = {}


class RefinedSet(BaseModel):
    """One component set refine played: its bins, its J_FF through F, its best trial's errors [unit]."""

    model_config = ConfigDict(extra="forbid")

    bins: list[int]
    j_ff: float  # through the surrogate, at the polished input [unit^2]
    max_abs_error: float
    max_abs_error_from_harmonics: float
    max_error_at_input_bins: float
    # what the sets are judged by: max |e| on the plant, on a rig over the harmonics the record resolves
    # (None in a manifest from before it)
    max_abs_error_resolved: float | None = None


class RefineMetrics(TrackingErrors):
    """The best trial (its tracking errors) against the first, errors in `unit`."""

    trials: int
    input_bins: list[int]  # the harmonics the input may use [-]
    # the first trial [unit]
    initial_max_abs_error: float
    initial_max_error_at_input_bins: float

    # max |e| of the error synthesised from the measured output's grid harmonics [unit]: on a rig, where
    # the time-domain max is mostly the logger's noise, the estimate of what a noise-free record shows
    initial_max_abs_error_from_harmonics: float | None = None
    max_abs_error_from_harmonics: float | None = None
    # the tracking figure the result is picked by (`refine.TRACKING`): max |e| on the plant; on a rig,
    # synthesised from the grid's harmonics and those above it that stand out of the record's noise [unit];
    # and which trial the result is (None in a manifest from before it)
    initial_max_abs_error_resolved: float | None = None
    max_abs_error_resolved: float | None = None
    result_trial: int | None = None
    # what the trials drove down ("grid" or "input-bins": refine --match; a manifest from before --match
    # names none, and matched the input's bins), and J_FF measured on the plant (weighted mean square of
    # the output's error over the grid's features) [unit^2]
    match: str = "input-bins"
    initial_j_ff_measured: float | None = None
    j_ff_measured: float | None = None

    plant_overrides: dict[str, float]  # the plant played differs from the recipe's in these (SI)
    rig_seconds: float | None = None  # trials on a rig: the rig time they took [s]
    adapter: str | None = None
    # with sets > 1: each set refined, in the order played (lowest J_FF through F first); input_bins won
    sets: list[RefinedSet] | None = None
    # on a rig: the best trial's measurement noise at the input's bins, the largest standard error of a
    # bin's amplitude from the spread between the logged periods [unit]; warnings such as a noise floor
    noise_at_input_bins: float | None = None
    warnings: list[str] = []

    def headline(self) -> str:
        u = self.unit
        return (
            f"refine {self.reference}: max |e| {self.initial_max_abs_error:.4g} -> {self.max_abs_error:.4g} {u}, "
            f"at the input bins {self.initial_max_error_at_input_bins:.4g} -> {self.max_error_at_input_bins:.4g} "
            f"{u} in {self.trials} trials"
            + ("" if self.result_trial is None else f" (trial {self.result_trial} returned)")
            + (
                f", J_FF {_g(self.initial_j_ff_measured)} -> {_g(self.j_ff_measured)} {u}^2 (what --match grid lowers)"
                if self.match == "grid" and self.j_ff_measured is not None
                else ""
            )
            + ("" if not self.sets else f" on each of {len(self.sets)} component sets, bins {self.input_bins} best")
            + (
                ""
                if self.rig_seconds is None
                else f" ({self.rig_seconds:.0f} s on the {self.adapter} rig; from the measured harmonics "
                f"{_g(self.initial_max_abs_error_from_harmonics)} -> {_g(self.max_abs_error_from_harmonics)} {u}"
                + (
                    ""
                    if self.max_abs_error_resolved is None
                    else f", with the harmonics above the grid it resolves {_g(self.initial_max_abs_error_resolved)}"
                    f" -> {_g(self.max_abs_error_resolved)} {u}"
                )
                + ")"
            )
            + "".join(f"\nwarning: {w}" for w in self.warnings)
        )


METRICS: dict[str, type[StageMetrics]] = {
    "simulate": SimulateMetrics,
    "import": ImportMetrics,
    "campaign": CampaignMetrics,
    "spectra": SpectraMetrics,
    "surrogate": SurrogateMetrics,
    "generator": GeneratorMetrics,
    "validate": ValidateMetrics,
    "refine": RefineMetrics,
}


def metrics_of(stage: str, raw: dict, strict: bool = False) -> StageMetrics:
    """A manifest's metrics as the stage's model (validated: a manifest is data); `strict`: of the kinds
    the stage writes, nothing coerced (what verification asks, `store.shape_problems`)."""
    return METRICS[stage].model_validate(raw, strict=strict)
