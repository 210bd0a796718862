"""One training loop for both networks: tensors in memory, shuffled minibatches, Adam(W), a schedule,
validation every epoch, early stopping on it, the best weights kept, progress per epoch."""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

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


def train(
    model: torch.nn.Module,
    loss_fn: Callable[[torch.Tensor], torch.Tensor],
    train_x: torch.Tensor,
    val_x: torch.Tensor,
    cfg: Network,
    val_metric: Callable[[], float] | None = None,
    on_epoch: Callable[[dict], None] | None = None,
) -> TrainResult:
    """Minimise mean loss_fn(batch) over rows of train_x; stop early on the validation loss.

    `loss_fn(rows)` takes a tensor of row indices into the data the closure holds (train or val data
    selected by the caller through `train_x`/`val_x`, which are index tensors). The best weights (by
    validation loss) are loaded back into `model` before returning.
    """
    torch.manual_seed(cfg.seed)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = (
        torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        if cfg.weight_decay
        else torch.optim.Adam(params, lr=cfg.lr)
    )
    n = train_x.numel()
    bs = min(cfg.batch_size, n)
    steps = max(1, n // bs)
    sched = _scheduler(opt, cfg, steps)
    gen = torch.Generator().manual_seed(cfg.seed)
    best, best_epoch, best_state, stale = math.inf, 0, copy.deepcopy(model.state_dict()), 0
    hist = []
    t0 = time.perf_counter()
    epoch = 0
    for epoch in range(1, cfg.epochs + 1):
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
        hist.append(rec)
        if on_epoch is not None:
            on_epoch(rec)
        if val < best * (1 - 1e-6):
            best, best_epoch, stale = val, epoch, 0
            best_state = copy.deepcopy(model.state_dict())
        else:
            stale += 1
            if stale >= cfg.patience:
                break
    model.load_state_dict(best_state)
    model.eval()
    return TrainResult(best_epoch, best, epoch, time.perf_counter() - t0, hist)
