"""One training loop for both networks: tensors in memory, shuffled minibatches, Adam(W), a schedule,
validation every epoch, early stopping on it, the best weights kept, progress per epoch."""

from __future__ import annotations

import copy
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from .errors import UserError
from .schemas import Network


@dataclass
class TrainResult:
    """History of a training run: per-epoch losses, the best epoch, epochs run and seconds."""

    best_epoch: int
    best_val: float
    epochs_run: int
    seconds: float
    history: list[dict] = field(default_factory=list)

    def figures(self) -> dict:
        """What a learning stage's metrics report of the run: epochs run, the best one, seconds [s]."""
        return {"epochs_run": self.epochs_run, "best_epoch": self.best_epoch, "train_seconds": self.seconds}


def _scheduler(opt, cfg: Network, steps_per_epoch: int):
    total = cfg.epochs * steps_per_epoch
    if cfg.lr_schedule == "onecycle":
        return torch.optim.lr_scheduler.OneCycleLR(
            opt, max_lr=cfg.lr, total_steps=total, pct_start=0.15, div_factor=10.0, final_div_factor=100.0
        )
    if cfg.lr_schedule == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total, eta_min=cfg.lr * 1e-3)
    if cfg.lr_schedule == "step":  # the paper's EHA surrogate: lr for the first half, lr/2 after
        return torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, total // 2), gamma=0.5)
    return None


CHECKPOINT_EVERY = 10  # epochs between checkpoints: a few seconds of a laptop run, not minutes


def train(
    model: torch.nn.Module,
    loss_fn: Callable[[torch.Tensor], torch.Tensor],
    train_x: torch.Tensor,
    val_x: torch.Tensor,
    cfg: Network,
    val_metric: Callable[[], float] | None = None,
    on_epoch: Callable[[dict], None] | None = None,
    checkpoint: Path | None = None,
    rngs: tuple[torch.Generator, ...] = (),
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Minimise mean loss_fn(batch) over rows of train_x; stop early on the validation loss.

    `loss_fn(rows)` takes a tensor of row indices into the data the closure holds (train or val data
    selected by the caller through `train_x`/`val_x`, which are index tensors). The best weights (by
    validation loss) are loaded back into `model` before returning.

    With `checkpoint`, the whole training state (weights, optimiser, schedule, the shuffling generator
    and the caller's `rngs`, the best weights, the history) is written there every CHECKPOINT_EVERY
    epochs, and a run that finds one continues from it: a killed run resumes to the same weights, bit
    for bit. A checkpoint that does not fit (another network, a damaged file) is reported to `log` and
    training starts from the beginning.
    """
    if cfg.epochs == 0:  # a fine-tune that keeps its start (the caller refuses it for fresh weights)
        model.eval()
        return TrainResult(0, math.inf, 0, 0.0, [])
    torch.manual_seed(cfg.seed)
    n = train_x.numel()
    bs = min(cfg.batch_size, n)
    steps = max(1, n // bs)
    opt, sched, gen = _optimiser(model, cfg, steps)
    state = _State(math.inf, 0, copy.deepcopy(model.state_dict()), 0, [], 0)
    if checkpoint is not None and checkpoint.is_file():
        initial = (copy.deepcopy(model.state_dict()), [g.get_state() for g in rngs])
        resumed = _resume(checkpoint, model, opt, sched, (gen, *rngs), log)
        if resumed is None:  # back to the fresh start, every piece of it
            model.load_state_dict(initial[0])
            for g, st in zip(rngs, initial[1], strict=True):
                g.set_state(st)
            opt, sched, gen = _optimiser(model, cfg, steps)
        else:
            state = resumed
    t0 = time.perf_counter() - (state.hist[-1]["seconds"] if state.hist else 0.0)
    epoch = state.epoch
    for epoch in range(state.epoch + 1, cfg.epochs + 1):
        model.train()
        perm = train_x[torch.randperm(n, generator=gen)]
        tot = 0.0
        for s in range(steps):
            rows = perm[s * bs : (s + 1) * bs]
            loss = loss_fn(rows)
            if not torch.isfinite(loss):
                raise UserError(
                    f"training loss became {loss.item()} at epoch {epoch}: no model was written; lower the "
                    f"learning rate (lr = {cfg.lr:g}) or check the data for outliers"
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if sched is not None:
                sched.step()
            tot += float(loss.detach())
        model.eval()
        with torch.no_grad():
            val = float(loss_fn(val_x))
        if not math.isfinite(val):
            raise UserError(f"validation loss became {val} at epoch {epoch}: no model was written; lower lr")
        rec = {
            "epoch": epoch,
            "train": tot / steps,
            "val": val,
            "lr": opt.param_groups[0]["lr"],
            "seconds": time.perf_counter() - t0,
        }
        state.hist.append(rec)
        state.epoch = epoch
        if on_epoch is not None:
            on_epoch(rec)
        if val < state.best * (1 - 1e-6):
            state.best, state.best_epoch, state.stale = val, epoch, 0
            state.best_state = copy.deepcopy(model.state_dict())
        else:
            state.stale += 1
            if state.stale >= cfg.patience:
                break
        if checkpoint is not None and epoch % CHECKPOINT_EVERY == 0 and epoch < cfg.epochs:
            _save(checkpoint, model, opt, sched, (gen, *rngs), state)
    model.load_state_dict(state.best_state)
    model.eval()
    return TrainResult(state.best_epoch, state.best, epoch, time.perf_counter() - t0, state.hist)


def _optimiser(model: torch.nn.Module, cfg: Network, steps: int):
    """A fresh optimiser, schedule and shuffling generator for `cfg`."""
    params = [p for p in model.parameters() if p.requires_grad]
    opt = (
        torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        if cfg.weight_decay
        else torch.optim.Adam(params, lr=cfg.lr)
    )
    return opt, _scheduler(opt, cfg, steps), torch.Generator().manual_seed(cfg.seed)


@dataclass
class _State:
    """What the loop carries from epoch to epoch besides the model, optimiser and generators."""

    best: float
    best_epoch: int
    best_state: dict
    stale: int
    hist: list[dict]
    epoch: int


def _save(path: Path, model, opt, sched, gens, state: _State) -> None:
    """The training state, written to a temporary file and renamed: a kill leaves the old one or the new."""
    blob = {
        "model": model.state_dict(),
        "opt": opt.state_dict(),
        "sched": sched.state_dict() if sched is not None else {},
        "rngs": [g.get_state() for g in gens],
        "best": state.best,
        "best_epoch": state.best_epoch,
        "best_state": state.best_state,
        "stale": state.stale,
        "hist": state.hist,
        "epoch": state.epoch,
    }
    part = path.with_name(path.name + ".part")
    torch.save(blob, part)
    os.replace(part, path)


def _resume(path: Path, model, opt, sched, gens, log) -> _State | None:
    """Load a checkpoint into the model, optimiser, schedule and generators (read as tensors and plain
    values only); None, reported, if it does not fit (the caller then starts afresh)."""
    try:
        blob = torch.load(path, weights_only=True, map_location="cpu")
        if len(blob["rngs"]) != len(gens):
            raise ValueError(f"{len(blob['rngs'])} generator states for {len(gens)} generators")
        model.load_state_dict(blob["best_state"])  # the best weights must fit too: they are loaded at the end
        model.load_state_dict(blob["model"])
        opt.load_state_dict(blob["opt"])
        if sched is not None:
            sched.load_state_dict(blob["sched"])
        for g, st in zip(gens, blob["rngs"], strict=True):
            g.set_state(st)
        state = _State(
            float(blob["best"]), int(blob["best_epoch"]), blob["best_state"], int(blob["stale"]),
            list(blob["hist"]), int(blob["epoch"]),
        )  # fmt: skip
        if state.hist and not isinstance(state.hist[-1].get("seconds"), float):
            raise ValueError("its history has no time of its last epoch")
    except Exception as exc:  # a damaged or foreign checkpoint: start over rather than train on it
        if log is not None:
            log(f"checkpoint {path} not used ({type(exc).__name__}: {str(exc)[:120]}); training from the start")
        return None
    if log is not None:
        log(f"resuming training from the checkpoint at epoch {state.epoch} ({path})")
    return state
