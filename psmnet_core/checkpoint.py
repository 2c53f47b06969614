"""PSMNet checkpoints: one file with the model config, the weights and metadata.

The file is a plain dict of tensors / str / float / int / list / dict (nothing
else), so it loads with ``torch.load(weights_only=True)``:

    {"format": "psmnet-checkpoint", "format_version": 1,
     "config": PSMNetConfig.to_dict(), "state_dict": {name: tensor}, "metadata": {...}}

Metadata records what trained the weights (data, steps, ...) and their
evaluation figures; it must itself be made of those plain types.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional

import torch

from .atomic_io import atomic_open

FORMAT = "psmnet-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used; the message names the file and the reason."""


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """The checkpoint file does not exist."""


@dataclass
class Checkpoint:
    config: Dict[str, Any]
    state_dict: Dict[str, torch.Tensor]
    metadata: Dict[str, Any] = field(default_factory=dict)
    path: Optional[str] = None


def _plain(value: Any, where: str) -> Any:
    """Check that ``value`` is made only of weights_only-safe types; tuples become lists."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise TypeError(f"{where} has a non-string key {k!r}")
            out[k] = _plain(v, f"{where}.{k}")
        return out
    if hasattr(value, "item") and getattr(value, "shape", None) == ():  # numpy scalars
        return value.item()
    raise TypeError(f"{where} holds a {type(value).__name__}; checkpoints keep only tensors, str, int, float, bool, list, dict")


def save_checkpoint(path: str | os.PathLike, config: Mapping[str, Any], state_dict: Mapping[str, torch.Tensor], metadata: Optional[Mapping[str, Any]] = None) -> str:
    """Write a checkpoint atomically (temp file in the same folder, then os.replace); returns the path."""
    path = os.fspath(path)
    if hasattr(config, "to_dict"):
        config = config.to_dict()  # a PSMNetConfig
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": _plain(dict(config), "config"),
        "state_dict": {str(k): v.detach().cpu().clone() for k, v in state_dict.items()},
        "metadata": _plain(dict(metadata or {}), "metadata"),
    }
    with atomic_open(path, "wb", fsync=True) as f:
        torch.save(payload, f)
    return path


def load_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read and check a checkpoint (``weights_only=True``); CheckpointError says what is wrong."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointNotFoundError(f"checkpoint {path}: file does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - truncated, corrupt or unsafe pickles all land here
        raise CheckpointError(f"checkpoint {path}: unreadable (truncated, corrupt or not a PSMNet checkpoint): {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path}: not a PSMNet checkpoint (no 'format': {FORMAT!r} entry)")
    version = payload.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path}: format version {version!r}, this code reads version {FORMAT_VERSION}")
    config, state, meta = payload.get("config"), payload.get("state_dict"), payload.get("metadata", {})
    if not isinstance(config, dict):
        raise CheckpointError(f"checkpoint {path}: 'config' is missing or not a dict")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"checkpoint {path}: 'state_dict' is missing or holds non-tensors")
    if not isinstance(meta, dict):
        raise CheckpointError(f"checkpoint {path}: 'metadata' is not a dict")
    return Checkpoint(config=config, state_dict=state, metadata=meta, path=path)


def checkpoint_config(ckpt: Checkpoint):
    """The checkpoint's PSMNetConfig, its defaults filled in (as an export writes it), or CheckpointError."""
    from .model import PSMNetConfig

    try:
        return PSMNetConfig.from_dict(ckpt.config)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {ckpt.path or '<in memory>'}: its config does not build a model: {exc}") from exc


def build_model_from_checkpoint(ckpt: Checkpoint | str | os.PathLike, map_location: str | torch.device = "cpu"):
    """A PSMNet in eval mode with the checkpoint's config and weights (CheckpointError on any mismatch)."""
    from .model import PSMNet

    if not isinstance(ckpt, Checkpoint):
        ckpt = load_checkpoint(ckpt)
    where = ckpt.path or "<in memory>"
    cfg = checkpoint_config(ckpt)
    try:
        model = PSMNet(cfg)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {where}: its config does not build a model: {exc}") from exc
    own = model.state_dict()
    missing = sorted(set(own) - set(ckpt.state_dict))
    unexpected = sorted(set(ckpt.state_dict) - set(own))
    shapes = sorted(
        f"{k} {tuple(ckpt.state_dict[k].shape)} vs {tuple(own[k].shape)}"
        for k in set(own) & set(ckpt.state_dict)
        if tuple(own[k].shape) != tuple(ckpt.state_dict[k].shape)
    )
    if missing or unexpected or shapes:
        def show(items):
            return f"{items[:5]}{' ...' if len(items) > 5 else ''} ({len(items)})"
        hint = ""
        first = "encoder.conv1.weight"  # its input width says whether the weights were trained with edge channels
        if first in own and first in ckpt.state_dict and own[first].shape != ckpt.state_dict[first].shape:
            found = ckpt.state_dict[first].shape[1] if ckpt.state_dict[first].dim() == 4 else None
            hint = (f"; the config says edge_channels={cfg.edge_channels} ({own[first].shape[1]} input channels), "
                    f"the weights have {found} input channels: they belong to another model configuration")
        raise CheckpointError(
            f"checkpoint {where}: weights do not match its config: missing {show(missing)}, "
            f"unexpected {show(unexpected)}, shape mismatch {show(shapes)}{hint}"
        )
    bad = [k for k, v in ckpt.state_dict.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(f"checkpoint {where}: non-finite weights in {bad[:5]}")
    model.load_state_dict(ckpt.state_dict, strict=True)
    return model.to(map_location).eval()


