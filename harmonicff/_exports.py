"""The names `harmonicff` re-exports from `harmonicff.api` (one list: the package and the API module read it)."""

API = (
    "Feedforward",
    "SurrogateFit",
    "design",
    "fit_surrogate",
    "run_acquire",
    "run_all",
    "run_campaign",
    "run_excite",
    "run_export",
    "run_fit_generator",
    "run_fit_surrogate",
    "run_import",
    "run_refine",
    "run_simulate",
    "run_spectra",
    "run_validate",
)
