"""The estimator's options in one place: the dataclass the estimator is built from, and the spec from which
the command-line flags of psmnet-infer and psmnet-replay and the ROS node's parameters are made.

A new option is added here once; every entry point then offers it under the same name, with the same
default, range and help.
"""
from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Dict, Iterable, Optional, Tuple

POSE_REFINEMENTS = ("none", "sp2", "sp2+align")
DEFAULT_POSE_REFINEMENT = "sp2+align"  # docs/pose_align.md: measured better than "sp2" with the current model
BACKENDS = ("torch", "onnxruntime")
POLYGON_METHODS = ("mostly_manhattan", "douglas_peucker")
MAX_POSE_TRANSLATION_M = 100.0  # a pair of panoramas of one room is never this far apart


@dataclass(frozen=True)
class OptionSpec:
    """How one option is offered: help text, allowed values, numeric range, and whether the node may change
    it while running (otherwise it is read-only there)."""

    help: str
    choices: Optional[Tuple[str, ...]] = None
    range: Optional[Tuple[float, float]] = None
    lo_open: bool = False
    hi_open: bool = False
    runtime: bool = False
    cli_aliases: Tuple[str, ...] = ()


@dataclass(frozen=True)
class EstimatorOptions:
    device: str = "cpu"
    backend: str = "torch"
    onnx_dir: str = ""  # empty: the checkpoint exported once into a cache folder
    pose_refinement: str = DEFAULT_POSE_REFINEMENT
    yaw_from_lines: bool = True
    boundary_snap: bool = False  # psmnet_core.pose.boundary_snap (measured, off by default: docs/pose_align.md)
    two_way: bool = True
    single_view_blend: float = 0.5  # psmnet_core.layout.view_fusion; 0: PSMNet's map alone
    single_view_checkpoint: str = ""  # empty: the shipped single-view model
    mirror_tta: bool = True  # psmnet_core.layout.mirror
    mask_threshold: float = 0.6
    polygon_method: str = "mostly_manhattan"
    manhattan_threshold_deg: float = 10.0
    max_pose_translation_m: float = MAX_POSE_TRANSLATION_M

    def __post_init__(self) -> None:
        for name, spec in SPECS.items():
            value = getattr(self, name)
            if spec.choices is not None and value not in spec.choices:
                raise ValueError(f"{name} must be one of {', '.join(spec.choices)}, got {value!r}")
            if spec.range is not None:
                lo, hi = spec.range
                bad = not (lo < value if spec.lo_open else lo <= value) or not (value < hi if spec.hi_open else value <= hi)
                if bad or value != value:  # NaN
                    raise ValueError(f"{name} must be in {'(' if spec.lo_open else '['}{lo:g}, {hi:g}"
                                     f"{')' if spec.hi_open else ']'}, got {value!r}")

    def estimator_kwargs(self) -> Dict[str, Any]:
        """Keyword arguments of PSMNetEstimator (the device is passed on its own)."""
        out = asdict(self)
        out.pop("device")
        out["onnx_dir"] = out["onnx_dir"] or None
        out["single_view_checkpoint"] = out["single_view_checkpoint"] or None
        return out

    def changed_kwargs(self) -> Dict[str, Any]:
        """Only the estimator keyword arguments that differ from the defaults (what a user chose)."""
        default = EstimatorOptions().estimator_kwargs()
        return {k: v for k, v in self.estimator_kwargs().items() if v != default[k]}


SPECS: Dict[str, OptionSpec] = {
    "device": OptionSpec("cpu, cuda or cuda:N (CUDA falls back to the CPU with a warning)"),
    "backend": OptionSpec("torch (eager PyTorch) or onnxruntime (the graphs of psmnet-export, on the CPU)",
                          choices=BACKENDS),
    "onnx_dir": OptionSpec("folder made by psmnet-export for the onnxruntime backend (empty: the checkpoint "
                           "exported once into ~/.cache/psmnet-ros/onnx)"),
    "pose_refinement": OptionSpec("sp2: the network's pose; sp2+align: then register the predicted floor boundaries "
                                  "(docs/pose_align.md); none: the pose guess is exact", choices=POSE_REFINEMENTS),
    "yaw_from_lines": OptionSpec("fix the yaw's remainder modulo 90 deg from both images' wall lines and keep the "
                                 "multiple of 90 deg nearest the guess (psmnet_core.pose.manhattan; docs/pose_align.md)"),
    "boundary_snap": OptionSpec("sp2+align: place each floor boundary the registration aligns on the strongest "
                                "image edge near it, in the input images at up to 512 rows (psmnet_core.pose."
                                "boundary_snap; docs/pose_align.md)"),
    "two_way": OptionSpec("a second network pass with B as the anchor (on the first pass's panorama features); the "
                          "layout comes from a top-down view twice as wide, so big rooms are not cut at its edge "
                          "(docs/results.md, \"Two-way fusion\")"),
    "single_view_blend": OptionSpec("share of the single-view model's two floors (merged through the refined pose) "
                                    "in the floor map the layout is read from; 0: PSMNet's map alone "
                                    "(docs/results.md, \"Blending in the single views\")", range=(0.0, 1.0)),
    "single_view_checkpoint": OptionSpec("single-view model .pt for single_view_blend (empty: the shipped "
                                         "single_view_default.pt)"),
    "mirror_tta": OptionSpec("also run the networks on the left-right mirrored panoramas and average the floor "
                             "maps (test-time augmentation, about twice the network time; docs/results.md)"),
    "mask_threshold": OptionSpec("probability above which a top-down pixel is floor", range=(0.0, 1.0), lo_open=True,
                                 hi_open=True),
    "polygon_method": OptionSpec("post-processing of the floor map into a polygon", choices=POLYGON_METHODS,
                                 cli_aliases=("--method",)),
    "manhattan_threshold_deg": OptionSpec("layout edges within this angle (deg) of the dominant directions are "
                                          "snapped to them", range=(0.0, 45.0), lo_open=True),
    "max_pose_translation_m": OptionSpec("pose guesses farther than this (m) from the anchor are refused (a wrong "
                                         "unit or a broken odometry)", range=(0.01, 1.0e6), runtime=True),
}
assert set(SPECS) == {f.name for f in fields(EstimatorOptions)}  # one spec per option, checked at import


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_cli_arguments(parser: argparse.ArgumentParser, skip: Iterable[str] = ()) -> None:
    """One flag per option (``--pose-refinement``, ``--two-way``, ...), with the spec's range and choices."""
    from .cli_io import float_in

    defaults = EstimatorOptions()
    for name, spec in SPECS.items():
        if name in skip:
            continue
        default = getattr(defaults, name)
        names = [_flag(name), *spec.cli_aliases]
        if isinstance(default, bool):
            # an option that is on by default needs its --no- form to be turned off
            action = argparse.BooleanOptionalAction if default else "store_true"
            parser.add_argument(*names, dest=name, action=action, default=default, help=spec.help)
        elif isinstance(default, float):
            lo, hi = spec.range
            parser.add_argument(*names, dest=name, default=default,
                                type=float_in(lo, hi, lo_open=spec.lo_open, hi_open=spec.hi_open),
                                help=f"{spec.help} (default {default:g})")
        elif name == "onnx_dir":
            parser.add_argument("--onnx", dest=name, type=Path, default=None, help=spec.help)
        else:
            parser.add_argument(*names, dest=name, default=default, choices=spec.choices,
                                help=f"{spec.help} (default {default})" if default != "" else spec.help)


def from_cli(args: argparse.Namespace) -> EstimatorOptions:
    """The options the command line gave (flags a tool did not offer keep their defaults)."""
    given = {}
    for name in SPECS:
        if hasattr(args, name):
            value = getattr(args, name)
            given[name] = str(value) if name == "onnx_dir" and value is not None else value
    given = {k: v for k, v in given.items() if v is not None}
    return EstimatorOptions(**given)
