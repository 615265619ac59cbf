"""Checking a torch device name given on the command line, before any work."""

from __future__ import annotations

import torch

from madg.errors import InvalidValueError


def check_device(name: str) -> torch.device:
    """The torch device ``name`` names; a malformed name (``bogus``) or an unavailable
    accelerator (``cuda`` without CUDA) raises InvalidValueError in one line."""
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError, TypeError):
        raise InvalidValueError(f"unknown device {name!r}; use cpu, cuda or cuda:I") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise InvalidValueError(f"device {name!r} requested but CUDA is not available")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise InvalidValueError(f"device {name!r}: there are only "
                                    f"{torch.cuda.device_count()} CUDA devices")
    elif device.type != "cpu":
        raise InvalidValueError(f"device {name!r} is not supported; use cpu or cuda")
    return device
