"""Inference API: a trained PSMNet turned into refined poses and joint layouts in metres.

    est = PSMNetEstimator()                       # the shipped default checkpoint, on the CPU
    result = est.estimate(anchor_rgb, secondary_rgb, (x, y, yaw), camera_height=1.6)
    result.pose, result.covariance, result.layout  # metres / radians, anchor frame (CONVENTIONS 3-4)

Panoramas are RGB uint8 (H, W, 3) with W = 2H of any size; they are resized to
the model's input size with ``cv2.INTER_AREA``. The model works in camera-height
units; poses, covariances and polygons are converted to metres here.
"""
from __future__ import annotations

import dataclasses
import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import cv2
import numpy as np
import torch

from .checkpoint import Checkpoint, build_model_from_checkpoint, checkpoint_config, load_checkpoint
from .cli_io import short_repr
from .estimator_options import (BACKENDS, DEFAULT_POSE_REFINEMENT, MAX_POSE_TRANSLATION_M,  # noqa: F401 - re-exported
                                POLYGON_METHODS, POSE_REFINEMENTS, EstimatorOptions)
from .estimate import PairEstimate, TranslationCandidate
from .geometry.equirect import check_equirect_shape
from .pose.boundary_snap import pair_edge_maps
from .pose.pose_align import AlignConfig, BoundaryPoseRefiner, search_translation
from .layout.two_way import canvas_grid, two_way_probs
from .layout.mirror import mirrored_joint_probs
from .layout.view_fusion import blend_with_single_views, single_view_outputs

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "psmnet_default.pt"
DEFAULT_SINGLE_VIEW_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "single_view_default.pt"
# pose refinements: "none": the pose is known exactly and the layout uses it as given (the paper's
# ground-truth-pose setting); "sp2": the network's pose; "sp2+align": then register the two predicted floor
# boundaries (psmnet_core.pose.pose_align), starting from the network's pose, keeping it when the registration is
# unreliable. The option names, defaults and ranges live in estimator_options.

# with the yaw set from the wall lines (median error under 1 deg on the real tour), the registration holds it
# and fits the translation only: searching the yaw too (+-40 deg, or even +-3), low-overlap pairs find wrong
# fits (docs/pose_align.md, "Translation only")
LINE_YAW_ALIGN = {"fix_yaw": True}
# the line yaw's error on the real tour: median 0.44 deg, 90th percentile 1.4, worst 1.65 (docs/pose_align.md)
LINE_YAW_SIGMA_RAD = math.radians(1.5)
LINE_YAW_MAX_HEIGHT = 256  # rows of the images the line yaw is computed from (manhattan works at 256 x 512)


def exported_onnx_dir(ckpt: Checkpoint) -> Path:
    """The ONNX export of a checkpoint, made once into a cache folder keyed by the file's content
    (``$PSMNET_ONNX_CACHE``, default ~/.cache/psmnet-ros/onnx)."""
    import hashlib

    from .onnx_export import export_onnx

    digest = hashlib.sha256(Path(ckpt.path).read_bytes()).hexdigest()[:16]
    root = Path(os.environ.get("PSMNET_ONNX_CACHE", Path.home() / ".cache" / "psmnet-ros" / "onnx"))
    folder = root / digest
    if not folder.is_dir():
        try:
            export_onnx(ckpt.path, folder)
        except Exception:
            if not folder.is_dir():  # another process may have exported it meanwhile
                raise
    return folder


def line_yaw_candidates(anchor: torch.Tensor, secondary: torch.Tensor) -> List[Optional[np.ndarray]]:
    """``line_yaw_from_images`` of every pair of a batch of (N, 3, H, W) images in [0, 1]."""
    def rgb(t: torch.Tensor) -> np.ndarray:
        return (t.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255.0 + 0.5).astype(np.uint8)

    return [line_yaw_from_images(rgb(a), rgb(b)) for a, b in zip(anchor, secondary)]


def wall_direction(rgb: np.ndarray, max_height: int = LINE_YAW_MAX_HEIGHT) -> Any:
    """The wall direction (``pose.manhattan.ManhattanYaw``) of one RGB uint8 panorama of any size, larger ones
    first reduced to ``max_height`` rows, the line detector's working size."""
    from .pose.manhattan import manhattan_yaw

    if rgb.shape[0] > max_height:
        rgb = cv2.resize(rgb, (2 * max_height, max_height), interpolation=cv2.INTER_AREA)
    return manhattan_yaw(rgb)


def line_yaw_from_images(anchor_rgb: np.ndarray, secondary_rgb: np.ndarray,
                         max_height: int = LINE_YAW_MAX_HEIGHT) -> Optional[np.ndarray]:
    """Per pair, the four yaws of B in A that line up the wall lines of both images (psmnet_core.pose.manhattan),
    or None where either image has no clear wall direction. RGB uint8 panoramas of any size (``wall_direction``)."""
    from .pose.manhattan import relative_yaw_candidates

    return relative_yaw_candidates(wall_direction(anchor_rgb, max_height), wall_direction(secondary_rgb, max_height))


def _snap_to_lines(pose: torch.Tensor, guess: torch.Tensor, candidates: Sequence[Optional[np.ndarray]]) -> torch.Tensor:
    """``pose`` with its yaw replaced by the line candidate nearest the guess's yaw (the paper's guesses are
    within 40 deg, so the nearest multiple of 90 deg is the right one; SP2's yaw measured worse as the
    reference on real pairs, docs/pose_align.md)."""
    from .pose.manhattan import snap_yaw

    out = pose.detach().clone()
    g = guess.detach().double().cpu().numpy()
    for k, cand in enumerate(candidates):
        if cand is not None:
            out[k, 2] = snap_yaw(float(g[k, 2]), cand)
    return out


def _in_metres(pose_units: np.ndarray, cov_units: Optional[np.ndarray], h: float) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """A pose (3,) and its (3, 3) covariance (or None) from camera-height units into metres (the yaw as it is)."""
    s = np.array([h, h, 1.0])
    return np.asarray(pose_units, np.float64) * s, None if cov_units is None else np.asarray(cov_units) * np.outer(s, s)


def _with_line_yaw(cov: np.ndarray) -> np.ndarray:
    """A copy of a (3, 3) pose covariance whose yaw is the wall lines' (held by the registration): the yaw row and
    column cleared and its variance LINE_YAW_SIGMA_RAD squared."""
    cov = np.array(cov, np.float64)
    cov[2, :] = cov[:, 2] = 0.0
    cov[2, 2] = LINE_YAW_SIGMA_RAD ** 2
    return cov


def registration_logits(stage: Any, single_view_equi: Optional[Tuple[torch.Tensor, torch.Tensor]] = None,
                        single_view_share: float = 0.0) -> Tuple[torch.Tensor, torch.Tensor]:
    """The equirect floor logits (anchors', secondaries') whose boundaries the registration aligns: PSMNet's
    pose stage's, blended ``(1 - share) x`` with ``share x`` the single-view model's (``single_view_equi``)."""
    logits_a, logits_b = stage.equi_logits_anchor, stage.equi_logits_secondary
    if single_view_equi is not None and single_view_share > 0.0:
        s = float(single_view_share)
        logits_a = (1.0 - s) * logits_a + s * single_view_equi[0].to(logits_a)
        logits_b = (1.0 - s) * logits_b + s * single_view_equi[1].to(logits_b)
    return logits_a, logits_b


def boundary_members(stage: Any, single_view_passes: Optional[Tuple[Sequence[torch.Tensor], Sequence[torch.Tensor]]],
                     single_view_share: float = 0.0) -> Optional[Tuple[list, list]]:
    """The logits blended into the registration's boundaries, each on its own (anchors', secondaries'): PSMNet's
    and every pass of the single-view model (``single_view_outputs``' ``equi_passes``); None without the single
    views (nothing to compare)."""
    if single_view_passes is None or single_view_share <= 0.0:
        return None
    return ([stage.equi_logits_anchor, *single_view_passes[0]], [stage.equi_logits_secondary, *single_view_passes[1]])


def run_stages(model: torch.nn.Module, anchor: torch.Tensor, secondary: torch.Tensor, pose_guess: torch.Tensor,
               pose_refinement: str, align_config: Optional[Any] = None, yaw_from_lines: bool = False,
               line_candidates: Optional[Sequence[Optional[np.ndarray]]] = None,
               single_view_equi: Optional[Tuple[torch.Tensor, torch.Tensor]] = None,
               single_view_share: float = 0.0,
               single_view_passes: Optional[Tuple[Sequence[torch.Tensor], Sequence[torch.Tensor]]] = None,
               boundary_edges: Optional[Sequence[Optional[Tuple[np.ndarray, np.ndarray]]]] = None,
               ) -> Tuple[dict, list]:
    """The network as the estimator and the evaluation run it: pose stage -> refinement -> layout stage.

    ``pose_refinement``: "none" (the layout through the guess, taken as exact), "sp2" (through SP2's pose)
    or "sp2+align" (SP2's pose registered by the floor boundaries of both views where that is reliable,
    psmnet_core.pose.pose_align). ``yaw_from_lines`` (with "sp2" or "sp2+align"): the yaw is first set from the
    wall lines of both images (psmnet_core.pose.manhattan) where both have a clear direction; the registration
    then starts there and holds that yaw, fitting the translation only (``LINE_YAW_ALIGN``). ``line_candidates``: per
    pair, the candidates from larger images than the network's (``line_yaw_from_images``); None: from
    ``anchor`` and ``secondary`` as given. ``single_view_equi``: the single-view model's equirect floor logits
    (N, 1, H, W) of the anchors and of the secondaries; with "sp2+align" the registration then aligns the
    boundaries of (1 - ``single_view_share``) x PSMNet's logits + ``single_view_share`` x the single view's
    (psmnet_core.layout.view_fusion; docs/results.md). ``boundary_edges``: per pair None or the edge maps of its
    images at their own resolution (``pose.boundary_snap.pair_edge_maps``), on whose edges the registration
    places its boundaries (``AlignConfig.snap_radius_deg``); None: the boundaries as the network gives them.
    Returns the output dict
    (``pose`` is the pose the layout used, ``line_yaw`` per pair whether the line yaw was used, ``stage`` the
    pose stage, whose features two-way's reverse pass reuses, ``boundary_spreads`` per pair the registration's
    boundary spreads of both views, Nones where it had none) and, for "sp2+align", the (AlignResult,
    milliseconds) of each pair."""
    if pose_refinement not in POSE_REFINEMENTS:
        raise ValueError(f"pose_refinement must be one of {POSE_REFINEMENTS}, got {pose_refinement!r}")
    stage = model.pose_stage(anchor, secondary, pose_guess)
    align: list = []
    spreads: list = [(None, None)] * len(pose_guess)
    use_lines = [False] * len(pose_guess)
    line_ms = 0.0
    if pose_refinement == "none":
        pose = pose_guess.to(stage.pose.dtype)
    else:
        pose = stage.pose
        if yaw_from_lines:
            t0 = time.perf_counter()
            candidates = (list(line_candidates) if line_candidates is not None
                          else line_yaw_candidates(anchor, secondary))
            if len(candidates) != len(pose_guess):
                raise ValueError(f"line_candidates holds {len(candidates)} entries for {len(pose_guess)} pairs")
            use_lines = [c is not None for c in candidates]
            pose = _snap_to_lines(pose, pose_guess, candidates)
            line_ms = (time.perf_counter() - t0) * 1e3 / max(len(candidates), 1)
        if pose_refinement == "sp2+align":
            base = align_config or AlignConfig()
            narrow = dataclasses.replace(base, **LINE_YAW_ALIGN)
            refiner = BoundaryPoseRefiner(base)
            logits_a, logits_b = registration_logits(stage, single_view_equi, single_view_share)
            pose = refiner(pose.detach(), logits_a, logits_b, configs=[narrow if u else base for u in use_lines],
                           members=boundary_members(stage, single_view_passes, single_view_share),
                           edges=boundary_edges)
            align, spreads = refiner.results, refiner.spreads
    out = {
        "equi_logits_anchor": stage.equi_logits_anchor,
        "equi_logits_secondary": stage.equi_logits_secondary,
        "topdown_logits": model.layout_stage(stage, secondary, pose),
        "pose": pose,
        "pose_log_scale": stage.pose_log_scale,
        "line_yaw": use_lines,
        "line_yaw_ms": line_ms,  # per pair
        "stage": stage,  # the pose stage, whose features a reverse pass reuses (two-way fusion)
        "boundary_spreads": spreads,  # per pair, the registration's boundary spreads of both views (or Nones)
    }
    return out, align


def layout_probs(model: torch.nn.Module, anchor: torch.Tensor, secondary: torch.Tensor, out: dict,
                 grid: Any, views: Optional[Tuple[Sequence[np.ndarray], Sequence[np.ndarray]]] = None,
                 single_view_share: float = 0.0, mirror: bool = False) -> Tuple[np.ndarray, float]:
    """The (N, S, S) floor map the layout is read from, as the estimator and the evaluation make it from
    ``run_stages``' output: PSMNet's map, averaged with the mirrored pair's through the mirrored pose
    (``mirror``, psmnet_core.layout.mirror), then blended with the single views' maps ``views`` (anchors',
    secondaries') through the pose the layout used (psmnet_core.layout.view_fusion). Also returns the
    mirrored pass's milliseconds per pair."""
    prob = torch.sigmoid(out["topdown_logits"].float())[:, 0].cpu().numpy()
    mirror_ms = 0.0
    if mirror:
        t0 = time.perf_counter()
        prob = 0.5 * (prob + mirrored_joint_probs(model, anchor, secondary, out["pose"]))
        mirror_ms = (time.perf_counter() - t0) * 1e3 / max(len(prob), 1)
    if views is not None:
        pose = out["pose"].double().cpu().numpy()
        view_a, view_b = views
        prob = np.stack([blend_with_single_views(prob[k], view_a[k], view_b[k], pose[k], grid, single_view_share)
                         for k in range(len(prob))])
    return prob, mirror_ms


def _model_from_checkpoint(ckpt: Checkpoint, backend: str, onnx_dir: Union[str, os.PathLike, None],
                           num_threads: Optional[int]) -> torch.nn.Module:
    """The network of ``ckpt`` on ``backend``: eager PyTorch, or its exported graphs (``onnx_dir``, by default
    the checkpoint exported once into the cache) checked against its config."""
    if backend != "onnxruntime":
        return build_model_from_checkpoint(ckpt)
    from .onnx_export import OnnxPSMNet

    folder = onnx_dir if onnx_dir is not None else exported_onnx_dir(ckpt)
    expect = checkpoint_config(ckpt).to_dict()
    return OnnxPSMNet(folder, expect_config=expect, num_threads=num_threads)


def resolve_device(device: Union[str, torch.device]) -> torch.device:
    """``cpu``, ``cuda`` or ``cuda:N``; CUDA falls back to the CPU with a warning when unavailable."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"unknown device {device!r} (expected 'cpu', 'cuda' or 'cuda:N')") from exc
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            warnings.warn(f"device {device!r} requested but CUDA is not available; running on the CPU", RuntimeWarning, stacklevel=3)
            return torch.device("cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"device {device!r}: only {torch.cuda.device_count()} CUDA device(s) present")
    elif dev.type != "cpu":
        raise ValueError(f"unsupported device {device!r} (expected 'cpu', 'cuda' or 'cuda:N')")
    return dev


def _mask_to_polygon():
    """The post-processing function, imported lazily so the model side does not need it to load."""
    try:
        from .layout.postprocess import mask_to_polygon
    except ImportError as exc:  # pragma: no cover - only while the module is absent
        raise RuntimeError(
            "layout extraction needs psmnet_core.layout.postprocess.mask_to_polygon, which could not be imported: " f"{exc}"
        ) from exc
    return mask_to_polygon


# Sanity ranges of the inputs: a pair of panoramas of one room, a camera on a tripod, a robot or a helmet.
MAX_CAMERA_HEIGHT_M = 10.0
MIN_PANORAMA_HEIGHT = 64  # pixels; half the shipped model's input height


def validate_pose(pose_guess: Any, camera_height: Any,
                  max_translation_m: float = MAX_POSE_TRANSLATION_M) -> Tuple[np.ndarray, float]:
    """A finite (3,) pose (x, y metres, yaw radians) within ``max_translation_m`` of the anchor and a camera
    height in (0, MAX_CAMERA_HEIGHT_M] metres, or ValueError naming the problem."""
    try:
        pose = np.asarray(pose_guess, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"pose_guess must be three numbers (x, y, yaw), got {short_repr(pose_guess)}") from exc
    if pose.shape != (3,):
        raise ValueError(f"pose_guess must be three numbers (x, y, yaw), got {pose.size}")
    if not np.isfinite(pose).all():
        raise ValueError(f"pose_guess must be finite, got {pose.tolist()}")
    if np.hypot(pose[0], pose[1]) > max_translation_m:
        raise ValueError(
            f"pose_guess translation ({pose[0]:.6g}, {pose[1]:.6g}) m is more than {max_translation_m:g} m from the "
            "anchor; two panoramas of one room are never that far apart (check the units: metres)"
        )
    if abs(pose[2]) > 1e6:
        raise ValueError(f"pose_guess yaw {pose[2]:.6g} rad is not a sane angle (radians expected)")
    try:
        h = float(camera_height)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"camera_height must be a number of metres, got {short_repr(camera_height)}") from exc
    if not math.isfinite(h) or h <= 0 or h > MAX_CAMERA_HEIGHT_M:
        raise ValueError(
            f"camera_height must be a number of metres in (0, {MAX_CAMERA_HEIGHT_M:g}], got {short_repr(camera_height)}"
        )
    return pose, h


def prepare_panorama(image: Any, height: int, what: str = "panorama") -> torch.Tensor:
    """RGB uint8 (H, 2H, 3) -> float tensor (3, height, 2 height) in [0, 1] (INTER_AREA resize)."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{what} must be a numpy array (H, W, 3) uint8, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{what} must have shape (H, W, 3), got {image.shape}")
    if image.dtype != np.uint8:
        raise ValueError(f"{what} must be uint8 RGB, got dtype {image.dtype}")
    check_equirect_shape(image.shape[1], image.shape[0], what)
    if image.shape[0] < MIN_PANORAMA_HEIGHT:
        raise ValueError(
            f"{what} is {image.shape[1]}x{image.shape[0]}; panoramas need at least "
            f"{2 * MIN_PANORAMA_HEIGHT}x{MIN_PANORAMA_HEIGHT} pixels to give a layout"
        )
    if image.shape[0] != height:
        image = cv2.resize(image, (2 * height, height), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)


@dataclass
class PreparedPair:
    """A validated, resized pair ready for the network; poses in camera-height units."""

    anchor: torch.Tensor
    secondary: torch.Tensor
    pose_units: np.ndarray
    camera_height: float
    preprocess_ms: float
    line_candidates: Optional[np.ndarray] = None  # yaw_from_lines: from the input images, before resizing
    line_ms: float = 0.0  # the time those took
    # sp2+align: both images' edge maps (pose.boundary_snap), from the input images before resizing, and their time
    edges: Optional[Tuple[np.ndarray, np.ndarray]] = None
    edges_ms: float = 0.0


# the estimator's defaults are the entry points' (one spec: psmnet_core.estimator_options), so a
# PSMNetEstimator made in Python and one an entry point makes from its changed options agree
_DEFAULTS = EstimatorOptions()


class PSMNetEstimator:
    """Loads a PSMNet checkpoint onto a device and estimates pairs (single or batched).

    checkpoint:   path or :class:`Checkpoint`; None = the shipped default
                  ``psmnet_core/weights/psmnet_default.pt``. ``model`` passes a PSMNet directly.
    device:       "cpu", "cuda", "cuda:N" (CUDA falls back to the CPU with a warning).
    manhattan_threshold_deg, mask_threshold, polygon_method: post-processing options.
    num_threads:  calls ``torch.set_num_threads`` when given (otherwise the caller's setting stands).
    pose_refinement: "sp2" (the network's pose) or "sp2+align" (then the geometric registration of the
                  predicted floor boundaries, psmnet_core.pose.pose_align; its covariance is reported when it is
                  reliable, the network's pose and covariance otherwise). ``align_config`` tunes it.
                  "none" keeps the given pose (for a pose known exactly; the covariance is the network's).
    yaw_from_lines: with "sp2" or "sp2+align", the yaw is set first from the wall lines of both input
                  images (psmnet_core.pose.manhattan: the yaw modulo 90 deg, the multiple of 90 deg nearest the
                  guess), and the registration keeps within a few degrees of it; where an image has no
                  clear wall direction the network's yaw stands. On by default (docs/pose_align.md).
    boundary_snap: with "sp2+align", each floor boundary the registration aligns is placed on the strongest
                  intensity edge near it in the input image (reduced to 512 rows when larger;
                  psmnet_core.pose.boundary_snap), finer than the network's 128 rows. Off by default
                  (measured: docs/pose_align.md).
    backend:      "torch" (eager PyTorch) or "onnxruntime" (the exported graphs, psmnet_core.onnx_export, on
                  the CPU with ``num_threads`` intra-op threads); ``onnx_dir`` is the export's folder, by
                  default the checkpoint exported once into a cache folder (exported_onnx_dir).
    max_pose_translation_m: pose guesses farther than this from the anchor are refused (a wrong unit or
                  a corrupt message, not a pair of one room).
    two_way:      also run the network with the secondary view as the anchor and take the layout from a
                  top-down canvas twice as wide as A's view, B's pass filling it beyond A's grid
                  (psmnet_core.layout.two_way), so that big rooms are not cut at the view's edge; on by
                  default, on the first pass's panorama features. ``topdown_prob`` stays A's own (S, S) map.
    single_view_blend: share of the single-view model's two floor maps, merged through the refined pose, in
                  the map the layout is read from (psmnet_core.layout.view_fusion; 0.5 by default, 0: PSMNet's
                  map alone). The single-view model is ``single_view_checkpoint`` (None: the shipped
                  ``single_view_default.pt``) or ``single_view_model``; it runs on the same backend. A
                  ``model`` passed directly is used alone unless a single-view model or checkpoint is given too.
                  ``topdown_prob`` is then the blended map.
    mirror_tta:   also run PSMNet's layout (through the mirrored refined pose) and the single-view model on
                  the left-right mirrored panoramas and average the floor maps of both passes
                  (psmnet_core.layout.mirror); the pose is the first pass's. On by default; about twice
                  the network time.
    translation_search_m: with "sp2+align" and the line yaw, where the registration fails, also register from a
                  grid of starts ``translation_search_step_m`` apart within this radius (metres; 0, the default:
                  off) and return every reliable fit as ``translation_candidates``, for pose graphs
                  (psmnet_core.floorplan.candidates; docs/floorplan.md). ``translation_search_registered``: the
                  same around the registered pairs, their own fit first (measured, off by default).
    """

    def __init__(
        self,
        checkpoint: Union[str, os.PathLike, Checkpoint, None] = None,
        device: Union[str, torch.device] = _DEFAULTS.device,
        manhattan_threshold_deg: float = _DEFAULTS.manhattan_threshold_deg,
        mask_threshold: float = _DEFAULTS.mask_threshold,
        polygon_method: str = _DEFAULTS.polygon_method,
        num_threads: Optional[int] = None,
        model: Optional[torch.nn.Module] = None,
        pose_refinement: str = _DEFAULTS.pose_refinement,
        align_config: Optional[Any] = None,
        two_way: bool = _DEFAULTS.two_way,
        yaw_from_lines: bool = _DEFAULTS.yaw_from_lines,
        boundary_snap: bool = _DEFAULTS.boundary_snap,
        max_pose_translation_m: float = _DEFAULTS.max_pose_translation_m,
        backend: str = _DEFAULTS.backend,
        onnx_dir: Union[str, os.PathLike, None] = None,
        single_view_blend: float = _DEFAULTS.single_view_blend,
        mirror_tta: bool = _DEFAULTS.mirror_tta,
        single_view_checkpoint: Union[str, os.PathLike, Checkpoint, None] = None,
        single_view_model: Optional[torch.nn.Module] = None,
        translation_search_m: float = 0.0,
        translation_search_step_m: float = 0.5,
        translation_search_registered: bool = False,
    ) -> None:
        if pose_refinement not in POSE_REFINEMENTS:
            raise ValueError(f"pose_refinement must be one of {POSE_REFINEMENTS}, got {pose_refinement!r}")
        if polygon_method not in POLYGON_METHODS:
            raise ValueError(f"polygon_method must be one of {POLYGON_METHODS}, got {polygon_method!r}")
        if not 0.0 < mask_threshold < 1.0:
            raise ValueError(f"mask_threshold must be in (0, 1), got {mask_threshold}")
        if not 0.0 < manhattan_threshold_deg <= 45.0:  # NaN fails too
            raise ValueError(f"manhattan_threshold_deg must be in (0, 45] degrees, got {manhattan_threshold_deg}")
        if not max_pose_translation_m > 0.0:
            raise ValueError(f"max_pose_translation_m must be a positive number of metres, got {max_pose_translation_m}")
        if not 0.0 <= single_view_blend <= 1.0:  # NaN fails too
            raise ValueError(f"single_view_blend must be in [0, 1], got {single_view_blend}")
        if num_threads is not None and int(num_threads) < 1:
            raise ValueError(f"num_threads must be >= 1, got {num_threads}")
        if not (0.0 <= translation_search_m <= max_pose_translation_m):  # NaN fails too
            raise ValueError(f"translation_search_m must be in [0, max_pose_translation_m = {max_pose_translation_m:g}] "
                             f"metres, got {translation_search_m}")
        if not translation_search_step_m > 0.0:
            raise ValueError(f"translation_search_step_m must be a positive number of metres, got {translation_search_step_m}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if backend == "onnxruntime" and (model is not None or single_view_model is not None):
            raise ValueError("backend='onnxruntime' runs exported graphs; pass a checkpoint or onnx_dir, not a model")
        if num_threads is not None:
            torch.set_num_threads(int(num_threads))
        self.device = resolve_device(device)
        self.backend = backend
        self.metadata: dict = {}
        use_single_views = single_view_blend > 0.0 and (
            model is None or single_view_model is not None or single_view_checkpoint is not None)
        if model is None:
            if checkpoint is None:
                if not DEFAULT_CHECKPOINT.is_file():
                    raise FileNotFoundError(
                        f"the default PSMNet checkpoint {DEFAULT_CHECKPOINT} does not exist yet; train one with "
                        "`psmnet-train --config CONFIG.yaml` (it writes the checkpoint) or pass checkpoint=PATH"
                    )
                checkpoint = DEFAULT_CHECKPOINT
            ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
            self.metadata = dict(ckpt.metadata)
            self.checkpoint_path = ckpt.path
            model = _model_from_checkpoint(ckpt, backend, onnx_dir, num_threads)
        else:
            self.checkpoint_path = None
        self.model = model.to(self.device).eval()
        self.cfg = self.model.cfg
        if self.cfg.single_view:
            raise ValueError("this checkpoint holds a single-view model; PSMNetEstimator needs a two-view PSMNet")
        self.grid = self.cfg.grid
        self.manhattan_threshold_deg = float(manhattan_threshold_deg)
        self.mask_threshold = float(mask_threshold)
        self.polygon_method = polygon_method
        self.pose_refinement = pose_refinement
        self.align_config = align_config
        self.two_way = bool(two_way)
        self.yaw_from_lines = bool(yaw_from_lines)
        self.boundary_snap = bool(boundary_snap)
        self.max_pose_translation_m = float(max_pose_translation_m)
        # the wide search for pairs whose registration failed (0: off): for pose graphs, which gate its
        # candidates against the other pairs (psmnet_core.floorplan.candidates); about 0.1 s more a searched pair
        self.translation_search_m = float(translation_search_m) if pose_refinement == "sp2+align" else 0.0
        self.translation_search_step_m = float(translation_search_step_m)
        # the search around the registered pairs too, their own fit first: a pose graph can then tell a registration
        # with an equally good fit elsewhere (similar walls) from a clear one (floorplan.candidates, "ambiguous")
        self.translation_search_registered = bool(translation_search_registered)
        # the grid the layout is read from: A's view, or the two-way canvas (an odd size is refused here)
        self.layout_grid = canvas_grid(self.grid) if self.two_way else self.grid
        self.mirror_tta = bool(mirror_tta)
        self.single_view_blend = float(single_view_blend) if use_single_views else 0.0
        self.single_view_model = None
        if self.single_view_blend > 0.0:
            self.single_view_model = self._single_view(single_view_model, single_view_checkpoint, backend, num_threads)
            if self.single_view_model is None:
                self.single_view_blend = 0.0

    def _single_view(self, model: Optional[torch.nn.Module], checkpoint: Union[str, os.PathLike, Checkpoint, None],
                     backend: str, num_threads: Optional[int]) -> Optional[torch.nn.Module]:
        """The single-view model to blend in, checked against this PSMNet before anything is built or exported;
        None where the shipped one (neither given) does not fit."""
        if model is not None:
            problem = self._single_view_mismatch(model.cfg)
            if problem:
                raise ValueError(f"single_view_model: {problem}; pass a matching single-view model or single_view_blend=0")
            return model.to(self.device).eval()
        shipped = checkpoint is None
        if shipped:
            if not DEFAULT_SINGLE_VIEW_CHECKPOINT.is_file():
                raise FileNotFoundError(
                    f"the shipped single-view checkpoint {DEFAULT_SINGLE_VIEW_CHECKPOINT} is missing; pass "
                    "single_view_checkpoint=PATH or single_view_blend=0 (PSMNet's map alone)")
            checkpoint = DEFAULT_SINGLE_VIEW_CHECKPOINT
        ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
        problem = self._single_view_mismatch(checkpoint_config(ckpt))
        if problem and shipped:
            # the shipped single-view model fits only the shipped PSMNet's sizes: a PSMNet trained at another
            # size runs alone, as it was trained, and says so
            warnings.warn(f"the shipped single-view model does not fit this PSMNet ({problem}); the layout comes "
                          "from PSMNet's map alone (pass single_view_checkpoint to blend one in)")
            return None
        if problem:
            raise ValueError(f"single_view_checkpoint {ckpt.path}: {problem}; pass a matching single-view "
                             "checkpoint or single_view_blend=0")
        # onnx_dir names PSMNet's graphs; the single-view model's are exported once into the cache
        return _model_from_checkpoint(ckpt, backend, None, num_threads).to(self.device).eval()

    def _single_view_mismatch(self, sv_cfg: Any) -> str:
        """What keeps a single-view model from blending with this PSMNet ("" when nothing)."""
        if not sv_cfg.single_view:
            return "it holds a two-view PSMNet, not a single-view model"
        if (sv_cfg.topdown_size, sv_cfg.topdown_fov_deg) != (self.cfg.topdown_size, self.cfg.topdown_fov_deg):
            return (f"its top-down grid ({sv_cfg.topdown_size} px, {sv_cfg.topdown_fov_deg:g} deg) differs from "
                    f"PSMNet's ({self.cfg.topdown_size} px, {self.cfg.topdown_fov_deg:g} deg)")
        if sv_cfg.equi_height != self.cfg.equi_height:
            return f"it takes {sv_cfg.equi_height}-row panoramas, PSMNet {self.cfg.equi_height}"
        return ""

    def single_view_layout(self, rgb: np.ndarray, camera_height: float,
                           mask_threshold: Optional[float] = None) -> np.ndarray:
        """One panorama's own visible layout (N, 2), metres, its frame, from the single-view model as the blend
        runs it (the mirrored pass with ``mirror_tta``), post-processed as the pair layouts are; for floor plans
        whose rooms are made of each panorama's own layout (psmnet_core.floorplan.rooms). ``mask_threshold``:
        the floor level (None: the estimator's); a floor plan's rooms, unions of several views, take a higher one."""
        if self.single_view_model is None:
            raise ValueError("this estimator has no single-view model (single_view_blend=0 or none that fits)")
        threshold = self.mask_threshold if mask_threshold is None else float(mask_threshold)
        if not 0.0 < threshold < 1.0:  # NaN fails too
            raise ValueError(f"mask_threshold must be in (0, 1), got {mask_threshold}")
        _, h = validate_pose((0.0, 0.0, 0.0), camera_height, self.max_pose_translation_m)
        x = prepare_panorama(rgb, self.cfg.equi_height, "panorama")[None].to(self.device)
        with torch.inference_mode():
            prob = single_view_outputs(self.single_view_model, x, mirror=self.mirror_tta)["topdown_prob"][0][0]
        poly = _mask_to_polygon()(prob, self.grid, self.polygon_method, threshold=threshold,
                                  gamma_deg=self.manhattan_threshold_deg)
        return np.asarray(poly.polygon, dtype=np.float64).reshape(-1, 2) * h

    @classmethod
    def from_options(cls, checkpoint: Union[str, os.PathLike, Checkpoint, None], options: EstimatorOptions,
                     num_threads: Optional[int] = None) -> "PSMNetEstimator":
        """The estimator an entry point's options describe (psmnet_core.estimator_options)."""
        return cls(checkpoint, device=options.device, num_threads=num_threads, **options.estimator_kwargs())

    # ------------------------------------------------------------------------------------------
    def prepare(self, anchor_rgb: np.ndarray, secondary_rgb: np.ndarray, pose_guess: Any, camera_height: float) -> PreparedPair:
        """Validate and resize one pair (ValueError naming the problem)."""
        t0 = time.perf_counter()
        pose, h = validate_pose(pose_guess, camera_height, self.max_pose_translation_m)
        a = prepare_panorama(anchor_rgb, self.cfg.equi_height, "anchor image")
        b = prepare_panorama(secondary_rgb, self.cfg.equi_height, "secondary image")
        units = np.array([pose[0] / h, pose[1] / h, pose[2]])
        t1 = time.perf_counter()
        # the wall lines from the images as given: the network's 128-row input loses the thin lines that
        # fix the yaw (on the real tour up to 5 deg of error from 128 rows, under 2 deg from 256)
        lines = line_yaw_from_images(anchor_rgb, secondary_rgb) if self.yaw_from_lines else None
        t2 = time.perf_counter()
        # the registration's boundaries at the images' own resolution (pose.boundary_snap)
        edges = pair_edge_maps(anchor_rgb, secondary_rgb) if self._snaps else None
        t3 = time.perf_counter()
        return PreparedPair(a, b, units, h, (t1 - t0) * 1e3, lines, (t2 - t1) * 1e3, edges,
                            (t3 - t2) * 1e3 if edges is not None else 0.0)

    @property
    def _snaps(self) -> bool:
        """Whether the registration places its boundaries on the images' edges (and so needs their edge maps)."""
        return (self.boundary_snap and self.pose_refinement == "sp2+align"
                and (self.align_config or AlignConfig()).snap_radius_deg > 0)

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def run_prepared(self, pairs: Sequence[PreparedPair]) -> List[PairEstimate]:
        """Run the network once on a batch of prepared pairs, then post-process each."""
        if not pairs:
            return []
        mask_to_polygon = _mask_to_polygon()
        self._sync()
        t0 = time.perf_counter()
        a = torch.stack([p.anchor for p in pairs]).to(self.device)
        b = torch.stack([p.secondary for p in pairs]).to(self.device)
        guess = torch.as_tensor(np.stack([p.pose_units for p in pairs]), dtype=torch.float32, device=self.device)
        with torch.inference_mode():
            sv_ms, views = 0.0, None
            if self.single_view_model is not None:
                t_sv = time.perf_counter()
                views = single_view_outputs(self.single_view_model, a, b, mirror=self.mirror_tta)
                sv_ms = (time.perf_counter() - t_sv) * 1e3 / len(pairs)
            # the alignment runs between SP2 and the layout branch, so the layout uses the aligned pose
            out, align = run_stages(self.model, a, b, guess, self.pose_refinement, self.align_config,
                                    yaw_from_lines=self.yaw_from_lines,
                                    line_candidates=[p.line_candidates for p in pairs],
                                    single_view_equi=None if views is None else views["equi_logits"],
                                    single_view_share=self.single_view_blend,
                                    single_view_passes=None if views is None else views["equi_passes"],
                                    boundary_edges=[p.edges for p in pairs])
            pose = out["pose"].double().cpu().numpy()
            scale = torch.exp(out["pose_log_scale"]).double().cpu().numpy()
            prob, mirror_ms = layout_probs(self.model, a, b, out, self.grid,
                                           None if views is None else views["topdown_prob"],
                                           self.single_view_blend, self.mirror_tta)
            layout_prob = prob
            if self.two_way:
                layout_prob = two_way_probs(self.model, a, b, out["pose"], prob, self.grid, out["stage"])
            candidates, search_ms = self._search_translations(pairs, out, align, views)
        self._sync()
        line_ms = out["line_yaw_ms"]
        model_ms = (((time.perf_counter() - t0) * 1e3 - sum(ms for _, ms in align) - sum(search_ms)) / len(pairs)
                    - line_ms - sv_ms - mirror_ms)
        results = []
        for k, p in enumerate(pairs):
            t1 = time.perf_counter()
            h = p.camera_height
            poly = mask_to_polygon(
                layout_prob[k], self.layout_grid, self.polygon_method, threshold=self.mask_threshold,
                gamma_deg=self.manhattan_threshold_deg,
            )
            layout = np.asarray(poly.polygon, dtype=np.float64).reshape(-1, 2) * h
            # Laplace(b) has variance 2 b^2; x and y scales are in camera heights
            var = 2.0 * scale[k] ** 2 * np.array([h * h, h * h, 1.0])
            pose_units, cov = pose[k], np.diag(var)
            post_ms = (time.perf_counter() - t1) * 1e3
            timing = {
                "preprocess_ms": p.preprocess_ms,
                "model_ms": model_ms,
                "postprocess_ms": post_ms,
            }
            if self.single_view_model is not None:
                timing["single_view"] = sv_ms
            if self.mirror_tta:
                timing["mirror"] = mirror_ms
            refinement = None
            if align:
                cov, refinement = self._alignment_report(align[k][0], cov, h)
                timing["align"] = align[k][1] + p.edges_ms
            if self.yaw_from_lines and self.pose_refinement != "none":
                refinement = dict(refinement or {"method": "sp2"})
                refinement["line_yaw"] = bool(out["line_yaw"][k])
                timing["line_yaw"] = p.line_ms + line_ms
                if out["line_yaw"][k]:
                    # the yaw came from the lines, not from the network's yaw head, and the registration
                    # held it (LINE_YAW_ALIGN)
                    cov = _with_line_yaw(cov)
            if self.translation_search_m > 0:
                timing["translation_search"] = search_ms[k]
            timing["total_ms"] = (p.preprocess_ms + model_ms + post_ms + timing.get("align", 0.0)
                                  + timing.get("line_yaw", 0.0) + timing.get("single_view", 0.0)
                                  + timing.get("mirror", 0.0) + timing.get("translation_search", 0.0))
            if len(pairs) > 1:
                timing["batch_size"] = float(len(pairs))
            results.append(
                PairEstimate(
                    pose=_in_metres(pose_units, None, h)[0],
                    covariance=cov,
                    layout=layout,
                    topdown_prob=prob[k],
                    timing_ms=timing,
                    layout_error=None if len(layout) >= 3 else (poly.reason or "no layout polygon found"),
                    camera_height=h,
                    refinement=refinement,
                    translation_candidates=candidates[k],
                )
            )
        return results

    def _search_translations(self, pairs: Sequence[PreparedPair], out: dict, align: list,
                             views: Optional[dict]) -> Tuple[List[List[TranslationCandidate]], List[float]]:
        """Per pair, the wide translation search's candidates (``translation_search_m``) and its milliseconds:
        only where the yaw came from the wall lines (the search holds the yaw; the network's own yaw is too loose
        to hold), and where the registration was not reliable unless ``translation_search_registered`` (a
        registered pair's candidates then start with its own fit)."""
        found: List[List[TranslationCandidate]] = [[] for _ in pairs]
        ms = [0.0] * len(pairs)
        todo = [k for k in range(len(align)) if self.translation_search_m > 0 and out["line_yaw"][k]
                and (self.translation_search_registered or not align[k][0].reliable)]
        if not todo:
            return found, ms
        logits_a, logits_b = registration_logits(out["stage"], None if views is None else views["equi_logits"],
                                                 self.single_view_blend)
        prob_a = torch.sigmoid(logits_a[:, 0]).float().cpu().numpy()
        prob_b = torch.sigmoid(logits_b[:, 0]).float().cpu().numpy()
        # an unreliable pair's pose is the registration's start, a registered one's its registered pose
        start = out["pose"].double().cpu().numpy()
        cfg = dataclasses.replace(self.align_config or AlignConfig(), **LINE_YAW_ALIGN)
        for k in todo:
            t0 = time.perf_counter()
            h = pairs[k].camera_height
            own = align[k][0]
            if own.reliable:  # a registered pair: its own fit first, then the search's others (not it again)
                pose, cov = _in_metres(own.pose, own.covariance, h)
                found[k].append(TranslationCandidate(pose, _with_line_yaw(cov), float(own.score)))
            for res in search_translation(prob_a[k], prob_b[k], start[k], self.translation_search_m / h,
                                          self.translation_search_step_m / h, cfg, *out["boundary_spreads"][k],
                                          edges=pairs[k].edges, exclude=[own.pose] if own.reliable else ()):
                pose, cov = _in_metres(res.pose, res.covariance, h)  # the yaw was held
                found[k].append(TranslationCandidate(pose, _with_line_yaw(cov), float(res.score)))
            ms[k] = (time.perf_counter() - t0) * 1e3
        return found, ms

    @staticmethod
    def _alignment_report(res: Any, cov_m: np.ndarray, h: float):
        """Covariance (metres) and refinement info of one pair's geometric registration."""
        info = {"method": "align" if res.reliable else "sp2", "reliable": bool(res.reliable), "score": float(res.score),
                "inlier_fraction": float(res.inlier_fraction)}
        if res.reason:
            info["reason"] = res.reason
        if res.reliable:
            cov_m = _in_metres(res.pose, res.covariance, h)[1]
        return cov_m, info

    # ------------------------------------------------------------------------------------------
    def estimate(self, anchor_rgb: np.ndarray, secondary_rgb: np.ndarray, pose_guess: Any, camera_height: float) -> PairEstimate:
        """Refined pose (metres, radians), its covariance and the joint layout (metres) of one pair."""
        return self.run_prepared([self.prepare(anchor_rgb, secondary_rgb, pose_guess, camera_height)])[0]

    def estimate_batch(self, pairs: Iterable[Union[Mapping[str, Any], Sequence[Any]]]) -> List[PairEstimate]:
        """Estimate several pairs with one network run.

        Each item is a dict (``anchor_rgb``, ``secondary_rgb``, ``pose_guess``,
        ``camera_height``) or a tuple in that order. A bad item raises ValueError
        naming its index.
        """
        prepared = []
        for i, item in enumerate(pairs):
            try:
                if isinstance(item, Mapping):
                    args = (item["anchor_rgb"], item["secondary_rgb"], item["pose_guess"], item["camera_height"])
                else:
                    args = tuple(item)
                    if len(args) != 4:
                        raise ValueError(f"expected (anchor_rgb, secondary_rgb, pose_guess, camera_height), got {len(args)} items")
                prepared.append(self.prepare(*args))
            except KeyError as exc:
                raise ValueError(f"pair {i}: missing field {exc.args[0]!r}") from exc
            except ValueError as exc:
                raise ValueError(f"pair {i}: {exc}") from exc
        return self.run_prepared(prepared)
