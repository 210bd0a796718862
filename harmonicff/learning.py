"""Training the two networks in memory: the surrogate F on arrays (U, Y), the generator G through a
frozen F. No files: the stages (pipeline.surrogate, pipeline.generator) and a campaign's rounds
(sequential) call these, and keep what they write to themselves."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .errors import UserError
from .modelio import build_generator
from .nets import Surrogate, rotate, rotation_invariant_scale
from .objective import feature_weights, j_ff
from .progress import ProgressSink
from .references import reference_class_features
from .results import SurrogateMetrics
from .schemas import FrequencyGrid, Network
from .schemas import Generator as GeneratorCfg  # the schema; the network is nets.GeneratorNet
from .spectral import bin_amplitudes, peak_amplitudes
from .training import TrainResult, train


def split_indices(n: int, val_fraction: float, test_fraction: float, seed: int):
    """(train, validation, test) row indices of a seeded random split."""
    perm = np.random.default_rng(seed).permutation(n)
    n_val = max(1, int(round(n * val_fraction)))
    n_test = int(round(n * test_fraction))
    return perm[n_val + n_test :], perm[:n_val], perm[n_val : n_val + n_test]


@dataclass(frozen=True)
class TrainingRun:
    """How a network is trained, beside what on.

    Attributes
    ----------
    progress : where training reports its epochs
    device : the torch device it trains on
    init_state : weights to fine-tune from (a prior surrogate's, with its linear part and scales);
        None: fresh weights from the network's seed
    checkpoint : where training keeps its state and resumes from after a kill (training.train); None: none
    """

    progress: ProgressSink
    device: str = "cpu"
    init_state: dict | None = None
    checkpoint: Path | None = None


def train_surrogate(
    U: np.ndarray, Y: np.ndarray, tr: np.ndarray, va: np.ndarray, cfg: Network, run: TrainingRun
) -> tuple[Surrogate, TrainResult]:
    """The surrogate trained on rows `tr` of (U, Y) [input unit, SI output unit; packed features],
    early-stopped on rows `va`; (model in float64 on the CPU, the first member's training result with
    every member's seconds).

    With `cfg.members` > 1 each member is trained on its own from seed `cfg.seed + k` (weights, shuffling
    and time shifts; the split is the caller's), with its own checkpoint beside `run.checkpoint`, and the
    members become one ensemble F (their mean residual over the shared linear part and scales).
    """
    models, results = [], []
    for k in range(cfg.members):
        member = cfg if k == 0 else cfg.model_copy(update={"seed": cfg.seed + k})
        init = None if run.init_state is None else member_state(run.init_state, k)
        ck = run.checkpoint if k == 0 or run.checkpoint is None else run.checkpoint.with_name(f"checkpoint-{k}.pt")
        label = "fit-surrogate" if cfg.members == 1 else f"fit-surrogate {k + 1}/{cfg.members}"
        model, res = _train_one(U, Y, tr, va, member, TrainingRun(run.progress, run.device, init, ck), label)
        models.append(model)
        results.append(res)
    first = results[0]
    seconds = sum(r.seconds for r in results)
    return ensemble_of(models), TrainResult(first.best_epoch, first.best_val, first.epochs_run, seconds, first.history)


def member_state(state: dict, k: int) -> dict:
    """The state of a one-network surrogate for member k of an ensemble's (or a single surrogate's) state:
    the shared linear part and scales, and member k's MLP (the first member's where it has fewer)."""
    shared = {n: v for n, v in state.items() if not n.startswith(("net.", "extra."))}
    prefix = f"extra.{k - 1}." if k > 0 and any(n.startswith(f"extra.{k - 1}.") for n in state) else "net."
    return shared | {"net." + n[len(prefix) :]: v for n, v in state.items() if n.startswith(prefix)}


def ensemble_of(models: list[Surrogate]) -> Surrogate:
    """One surrogate whose residual is the mean of the members' (the first member itself for one)."""
    first = models[0]
    shared = {n: v for n, v in first.state_dict().items() if not n.startswith("net.")}
    for m in models[1:]:  # the same data and split give the same linear part and scales, bit for bit
        if not all(torch.equal(v, m.state_dict()[n]) for n, v in shared.items()):
            raise RuntimeError("ensemble members disagree on the linear part or the scales: not one ensemble")
    first.extra = torch.nn.ModuleList(m.net for m in models[1:])
    return first


def _train_one(
    U: np.ndarray, Y: np.ndarray, tr: np.ndarray, va: np.ndarray, cfg: Network, run: TrainingRun, label: str
) -> tuple[Surrogate, TrainResult]:
    """One network of the surrogate, trained as `train_surrogate` says."""
    progress, device, init_state = run.progress, run.device, run.init_state
    torch.manual_seed(cfg.seed)  # the initial weights too: same key, same model
    model = Surrogate(U.shape[1], cfg.hidden, cfg.activation)
    Ut = torch.as_tensor(U)
    Yt = torch.as_tensor(Y)
    if init_state is None:
        if cfg.epochs == 0:
            raise UserError("surrogate epochs = 0 trains nothing: only a fine-tune from a prior may keep its start")
        model.fit_scales(Ut[tr], Yt[tr], linear=cfg.linear_part)
    else:
        try:
            model.double().load_state_dict(init_state)
        except RuntimeError as exc:  # another shape of network
            raise UserError(
                f"the prior surrogate does not fit this recipe's network ({str(exc).splitlines()[0]}): give a "
                f"prior trained with the same surrogate section"
            ) from None
    model = model.to(device=device, dtype=torch.float32)
    Uf = Ut.to(device=device, dtype=torch.float32)
    Yf = Yt.to(device=device, dtype=torch.float32)
    gen = torch.Generator(device=device).manual_seed(cfg.seed + 1)

    def loss(batch):
        u, y = Uf[batch], Yf[batch]
        if model.training and cfg.augment_time_shift:
            theta = torch.rand(len(batch), generator=gen, device=device) * (2 * torch.pi)
            u, y = rotate(u, theta), rotate(y, theta)
        return torch.mean((model.forward_standardised(u) - model.residual_target(u, y)) ** 2)

    progress.start(cfg.epochs, label, unit="epoch")
    res = train(
        model,
        loss,
        torch.as_tensor(tr, device=device),
        torch.as_tensor(va, device=device),
        cfg,
        on_epoch=lambda r: progress.advance(1, train=r["train"], val=r["val"]),
        checkpoint=run.checkpoint,
        rngs=(gen,),
        log=progress.log,
    )
    progress.stop()
    return model.double().cpu(), res


@dataclass
class SurrogateFit:
    """A surrogate trained on spectra in memory: the model (float64, CPU), its training history, the
    training envelope (per-bin amplitude maxima, DC range [input unit]) and the metrics (MSEs in the
    report unit²)."""

    model: Surrogate
    history: list[dict]
    envelope: dict
    metrics: SurrogateMetrics
    test_rows: np.ndarray  # the rows of (U, Y) held out as the test split
    test_prediction: np.ndarray  # F on them [SI output unit]

    def predict(self, U: np.ndarray) -> np.ndarray:
        """Y_hat (N, 2H+1) [SI output unit] for inputs U_hat (N, 2H+1) [input unit], packed features."""
        with torch.no_grad():
            return self.model(torch.as_tensor(np.asarray(U, dtype=np.float64))).numpy()


def fit_on_arrays(
    U: np.ndarray, Y: np.ndarray, cfg: Network, scale: float, unit: str, run: TrainingRun
) -> SurrogateFit:
    """Train F on usable spectra (U, Y) [input unit, SI output unit; packed features], split by
    `cfg`'s fractions and seed, trained as `run` says, and measure it; `scale` turns the output into the report
    unit `unit`."""
    tr, va, te = split_indices(U.shape[0], cfg.val_fraction, cfg.test_fraction, cfg.seed)
    model, res = train_surrogate(U, Y, tr, va, cfg, run)
    with torch.no_grad():  # in blocks: a 5 x 256 net on 1.28 M rows at once would hold GBs of activations
        Ut = torch.as_tensor(U)
        pred = np.concatenate([model(Ut[i : i + 65536]).numpy() for i in range(0, len(Ut), 65536)])
        lin = model.bla(Ut).numpy()

    def mse(p, rows):
        return float(np.mean(((p[rows] - Y[rows]) * scale) ** 2)) if len(rows) else None

    # per test signal: a mean over signals can be held by a few (large DC-only outputs), which the median
    # and the worst tenth's share of the sum show
    by_signal = np.sort(np.mean(((pred[te] - Y[te]) * scale) ** 2, axis=1))
    worst = by_signal[len(by_signal) - max(1, len(by_signal) // 10) :]

    envelope = training_envelope(U[tr], Y[tr])
    metrics = SurrogateMetrics(
        unit=unit,
        train_mse=mse(pred, tr),
        val_mse=mse(pred, va),
        test_mse=mse(pred, te),
        linear_only_test_mse=mse(lin, te),
        test_mse_median_signal=float(np.median(by_signal)) if len(te) else None,
        test_worst_tenth_share=float(worst.sum() / by_signal.sum()) if len(te) and by_signal.sum() > 0 else None,
        signals_used=int(U.shape[0]),
        excluded=0,
        train=len(tr),
        val=len(va),
        test=len(te),
        **res.figures(),
    )
    return SurrogateFit(model, res.history, envelope, metrics, test_rows=te, test_prediction=pred[te])


def training_envelope(U: np.ndarray, Y: np.ndarray | None = None) -> dict:
    """The training envelope of inputs U [input unit]: per-bin amplitude maxima (`amp_max`) and the DC range
    (`dc_range`), which bound G's inputs, and the largest peak |u(t)| of one input (`input_peak_max`), which
    export sets the feedforward's peak against; with outputs Y [SI output unit], also the largest AC output
    amplitude (`output_amp_max`), which `reference_coverage` sets the reference class against."""
    env = {
        "amp_max": bin_amplitudes(U).max(axis=0).tolist(),
        "dc_range": [float(U[:, 0].min()), float(U[:, 0].max())],
        "input_peak_max": float(peak_amplitudes(U, (U.shape[1] - 1) // 2).max()),
    }
    if Y is not None:
        env["output_amp_max"] = float(bin_amplitudes(Y)[:, 1:].max())
    return env


# the class's largest output amplitude over the data's: above the first G must extrapolate F and is warned;
# above the second it cannot work (its inputs stay inside the data's envelope) and is refused; below the
# last the class uses a sliver of what F was trained on (a unit mix-up the other way, or a wasteful design)
COVERAGE_WARNED = 1.5
COVERAGE_REFUSED = 4.0
COVERAGE_NARROW = 1 / 20


def reference_coverage(envelope: dict, refs: np.ndarray) -> float | None:
    """The reference class's largest AC amplitude over the largest AC output amplitude of the surrogate's
    training data [-]; None for a surrogate whose envelope predates `output_amp_max`.

    Parameters
    ----------
    envelope : the surrogate's `training_envelope`
    refs : the class's references, packed features (N, 2H+1) [SI output unit]
    """
    data = envelope.get("output_amp_max")
    if data is None or not len(refs):
        return None
    return float(bin_amplitudes(refs)[:, 1:].max()) / max(data, 1e-300)


def check_reference_coverage(coverage: float | None, envelope: dict, scale: float, unit: str) -> list[str]:
    """Refuse (UserError) a reference class far outside the surrogate's outputs; return the warnings for one
    partly outside them, or within a sliver of them, else none.

    Parameters
    ----------
    coverage : `reference_coverage` [-] (None: not known, nothing is checked)
    envelope : the surrogate's `training_envelope`
    scale, unit : the report unit the messages are in (`unit` = SI * `scale`)
    """
    if coverage is None:
        return []
    data = envelope["output_amp_max"] * scale
    cls = coverage * data
    if coverage > COVERAGE_REFUSED:
        raise UserError(
            f"the reference class reaches an output amplitude of {cls:.4g} {unit}, {coverage:.3g}x the largest "
            f"in the surrogate's data ({data:.4g} {unit}): G cannot reach it, its inputs stay inside the data's "
            f"envelope. Are the recordings' units right (recording.json's output_unit; 57.3: degrees read as "
            f"radians, 1000: millimetres as metres)? Else record larger outputs (the excitation's ac_amplitude) "
            f"or narrow [generator.references] amplitude"
        )
    if coverage > COVERAGE_WARNED:
        return [
            f"the reference class reaches {cls:.4g} {unit}, {coverage:.3g}x the largest output in the surrogate's "
            f"data ({data:.4g} {unit}): G extrapolates F there; record larger outputs to trust it"
        ]
    if coverage < COVERAGE_NARROW:
        return [
            f"the reference class reaches only {cls:.4g} {unit}, {coverage:.3g} of the largest output in the "
            f"surrogate's data ({data:.4g} {unit}): F is fitted mostly where G never goes (are the recordings' "
            f"units right?)"
        ]
    return []


def generator_model_config(grid: FrequencyGrid, cfg: GeneratorCfg, envelope: dict) -> dict:
    """The model config of a generator for a grid, its schema and the surrogate's training envelope."""
    return {
        "n_features": grid.n_features,
        "hidden": cfg.network.hidden,
        "activation": cfg.network.activation,
        "harmonics": grid.harmonics,
        "max_components": cfg.max_components,
        "allowed_bins": grid.bins,
        "amp_max": envelope["amp_max"],
        "dc_range": envelope["dc_range"],
        "peak_limit": cfg.peak_input_limit,
    }


def validation_references(n: int, net) -> int:
    """How many class references G's training holds out for validation beside `n` training ones [-]."""
    return max(10, int(round(n * net.val_fraction)))


def fit_generator(
    surrogate,
    grid: FrequencyGrid,
    cfg: GeneratorCfg,
    envelope: dict,
    display_scale: float,
    progress: ProgressSink,
    device: str = "cpu",
    refs: np.ndarray | None = None,
):
    """Train G through the frozen F on `refs` (default: the class's draw, `reference_class_features`);
    returns (G, F, train result, train refs, val refs)."""
    net = cfg.network
    refs = reference_class_features(grid, cfg.references) if refs is None else refs
    n_val = validation_references(len(refs), net)
    val_refs = reference_class_features(grid, cfg.references, n_val, seed=cfg.references.seed + 1000)
    allr = torch.as_tensor(np.concatenate([refs, val_refs]))
    torch.manual_seed(net.seed)  # the initial weights too: same key, same model
    gen = build_generator(generator_model_config(grid, cfg, envelope))
    gen.bla.load_state_dict(surrogate.bla.state_dict())
    m, s_ = rotation_invariant_scale(allr[: len(refs)])
    gen.r_std.mean.copy_(m)
    gen.r_std.std.copy_(s_)
    gen.u_std.mean.zero_()
    gen.u_std.std.copy_(surrogate.x_std.std)
    surrogate = surrogate.to(device=device, dtype=torch.float32)
    for p in surrogate.parameters():
        p.requires_grad_(False)
    gen = gen.to(device=device, dtype=torch.float32)
    w = feature_weights(grid.harmonics, cfg.bin_weights).to(device=device, dtype=torch.float32)
    r = allr.to(device=device, dtype=torch.float32)
    s = float(display_scale)

    phase = {"select": False}

    def loss(rows):
        yr = r[rows]
        return j_ff(yr * s, surrogate(gen(yr, select=phase["select"])) * s, w)

    tr_rows = torch.arange(len(refs), device=device)
    va_rows = torch.arange(len(refs), len(allr), device=device)
    free = int(round(net.epochs * cfg.free_epochs_fraction))
    progress.start(net.epochs, "fit-generator", unit="epoch")
    hist: list[dict] = []
    if free:
        r1 = train(
            gen,
            loss,
            tr_rows,
            va_rows,
            net.model_copy(update={"epochs": free}),
            on_epoch=lambda rec: progress.advance(1, phase="free", train=rec["train"], val=rec["val"]),
        )
        hist = [dict(h, phase="free") for h in r1.history]
    phase["select"] = True
    res = train(
        gen,
        loss,
        tr_rows,
        va_rows,
        net.model_copy(update={"epochs": net.epochs - free}),
        on_epoch=lambda rec: progress.advance(1, phase="constrained", train=rec["train"], val=rec["val"]),
    )
    progress.stop()
    res.history = hist + [dict(h, phase="constrained", epoch=h["epoch"] + free) for h in res.history]
    res.epochs_run += free
    return gen.double().cpu(), surrogate.double().cpu(), res, refs, val_refs
