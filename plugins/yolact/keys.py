"""Checking a state dict against a network, key for key and shape for shape (no network imported here)."""

from __future__ import annotations

import torch

from semslam import PluginError

__all__ = ["WeightsError", "check_keys"]

_OPTIONAL_SUFFIX = ".num_batches_tracked"  # absent from some older checkpoints; harmless either way


class WeightsError(PluginError):
    """A YOLACT weights file is missing, unreadable or does not match the network."""


def _list(keys: list[str], limit: int = 12) -> str:
    shown = ", ".join(keys[:limit])
    return shown + (f", ... ({len(keys) - limit} more)" if len(keys) > limit else "")


def check_keys(expected: dict[str, torch.Tensor], state: dict[str, torch.Tensor], source: str, what: str) -> None:
    """Raise :class:`WeightsError` naming ``source`` and ``what`` (the network) unless ``state``
    has exactly the keys of ``expected`` (``num_batches_tracked`` may be absent), shape for shape."""
    missing = sorted(k for k in expected if k not in state and not k.endswith(_OPTIONAL_SUFFIX))
    unexpected = sorted(k for k in state if k not in expected)
    mismatched = sorted(f"{k} (file {tuple(state[k].shape)}, model {tuple(expected[k].shape)})" for k in expected if k in state and tuple(state[k].shape) != tuple(expected[k].shape))
    if missing or unexpected or mismatched:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing key(s): {_list(missing)}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s): {_list(unexpected)}")
        if mismatched:
            parts.append(f"{len(mismatched)} shape mismatch(es): {_list(mismatched)}")
        raise WeightsError(f"{source}: weights do not fit {what}:\n  " + "\n  ".join(parts))
