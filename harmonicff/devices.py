"""Which torch device a stage runs on: the one asked for, refused clearly when it is not there."""

from __future__ import annotations

import torch

from .errors import UserError


def require_device(name: str) -> torch.device:
    """torch.device for 'cpu' or 'cuda[:n]'; UserError (exit 2) when CUDA is asked for but absent, or the
    name is no device at all (torch's own error lists two dozen back ends harmonicff does not run on)."""
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError):
        raise UserError(f"--device {name!r}: use cpu or cuda[:n]") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise UserError(
                f"--device {name}: no CUDA device is available to this torch "
                f"({torch.__version__}); drop --device (CPU) or install a CUDA build of torch"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise UserError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) present")
    elif dev.type != "cpu":
        raise UserError(f"--device {name}: use cpu or cuda[:n]")
    return dev
