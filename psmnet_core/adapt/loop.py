"""The adaptation loop: fine-tune a PSMNet checkpoint on unlabeled pairs with the label-free losses.

Exact resume as ``psmnet_core.experiments.train`` does it: the pairs of step k and every random draw of that step
follow from (seed, k) alone (``datasets.sampling.sample_key``, ``train.step_seed``), and the state file
keeps the weights, the optimiser's state, the starting weights (for the pull) and the start's floor area
(for the drift check), so a run stopped at step k and resumed ends with the same weights, bit for bit,
as one that ran through. SIGTERM / SIGINT finish the step, save and stop (``train._StopOnSignal``).
"""
from __future__ import annotations

import json
import logging
import math
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

import torch

from ..atomic_io import atomic_write_text
from ..checkpoint import Checkpoint, build_model_from_checkpoint, load_checkpoint, save_checkpoint
from ..datasets import AugmentConfig, PairDataset, build_dataset, collate_pairs
from ..datasets.sampling import sample_key
from ..geometry import pose2d
from ..model import PSMNet, PSMNetConfig, psmnet_loss
from ..experiments.train import _atomic_torch_save, _StopOnSignal, step_seed
from ..estimator_options import EstimatorOptions
from .data import UnlabeledSet
from .losses import floor_area, teacher_losses, unlabeled_losses, weight_pull_loss, weighted_total
from .teacher import teacher_targets

log = logging.getLogger("psmnet.adapt")

STATE_FORMAT = "psmnet-adapt-state-1"
BN_MODES = ("frozen", "train")


class AreaDriftError(RuntimeError):
    """The predicted floor area moved too far from the start's: the run stops (a collapse guard)."""


@dataclass
class AdaptOptions:
    """What an adaptation run does; see docs/adapt.md for each option."""

    steps: int = 200
    batch_size: int = 2  # unlabeled pairs per step (each runs both ways)
    lr: float = 1e-5
    seed: int = 0
    # loss weights; 0 switches a loss off
    cross_view: float = 1.0
    cycle: float = 1.0
    photometric: float = 0.5
    # pseudo-labels: the start checkpoint run through the estimator (adapt/teacher.py); its top-down map
    # teaches the layout, its registered pose SP2's pose (0: off)
    teacher: float = 0.0
    teacher_pose: float = 0.0
    synthetic_ratio: float = 0.5  # labelled synthetic pairs per unlabeled pair in each step (0: none)
    synthetic_weight: float = 1.0  # weight of their supervised loss (model.losses.psmnet_loss)
    weight_pull: float = 1e-2  # L2 pull towards the starting weights
    # loss settings
    min_confidence: float = 0.0  # cross-view: cells where the two maps' confidence product is lower are left out
    # cross-view: the layout learns only from pairs whose refined poses compose to the identity within these
    # (camera heights, degrees; 0: unchecked)
    gate_translation: float = 0.15
    gate_yaw_deg: float = 3.0
    photometric_max_distance: float = 3.0  # camera heights from the anchor
    # collapse check: stop when the probe pairs' mean floor area leaves [start / (1 + f), start * (1 + f)]
    max_area_change: float = 0.5
    check_every: int = 25
    probe_pairs: int = 8
    bn: str = "frozen"  # batch norm: "frozen" (running statistics kept) or "train" (re-estimated on the batches)
    checkpoint_every: int = 50
    grad_clip: float = 1.0  # 0: off

    def __post_init__(self) -> None:
        for k in ("steps", "batch_size", "check_every", "probe_pairs", "checkpoint_every"):
            v = getattr(self, k)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"adapt option {k} must be an integer >= 1, got {v!r}")
        for k in ("lr", "cross_view", "cycle", "photometric", "teacher", "teacher_pose", "synthetic_ratio", "synthetic_weight", "weight_pull",
                  "min_confidence", "photometric_max_distance", "max_area_change", "grad_clip", "gate_translation",
                  "gate_yaw_deg"):
            v = getattr(self, k)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"adapt option {k} must be a finite number >= 0, got {v!r}")
        if not self.lr > 0:
            raise ValueError(f"adapt option lr must be > 0, got {self.lr}")
        if self.bn not in BN_MODES:
            raise ValueError(f"adapt option bn must be one of {BN_MODES}, got {self.bn!r}")
        if not (self.cross_view or self.cycle or self.photometric or self.teacher or self.teacher_pose):
            raise ValueError("every label-free loss is off (cross_view, cycle, photometric, teacher, teacher_pose "
                             "all 0): nothing to adapt to")

    @property
    def weights(self) -> Dict[str, float]:
        return {"cross_view": self.cross_view, "cycle": self.cycle, "photometric": self.photometric,
                "teacher": self.teacher, "teacher_pose": self.teacher_pose,
                "synthetic": self.synthetic_weight if self.synthetic_ratio > 0 else 0.0,
                "weight_pull": self.weight_pull}

    @property
    def synthetic_batch(self) -> int:
        return int(math.ceil(self.synthetic_ratio * self.batch_size)) if self.synthetic_ratio > 0 else 0

    def resume_key(self) -> Dict[str, Any]:
        """Every option but ``steps`` (a resumed run may be given more steps): they must match to resume."""
        d = asdict(self)
        d.pop("steps")
        return d


@dataclass
class AdaptPaths:
    out: Path  # the adapted checkpoint (psmnet_core.checkpoint format)
    state: Path  # resume state
    log: Path  # one JSON line per step
    pictures: Optional[Path] = None  # before/after picture (PNG)

    @classmethod
    def beside(cls, out: Path | str, pictures: bool = True) -> "AdaptPaths":
        out = Path(out)
        stem = out.name[:-3] if out.name.endswith(".pt") else out.name
        return cls(out, out.with_name(stem + ".state.pt"), out.with_name(stem + ".log.jsonl"),
                   out.with_name(stem + ".before_after.png") if pictures else None)


@dataclass
class AdaptResult:
    start: int
    done: int
    steps: int
    stopped: bool
    history: List[Dict[str, float]] = field(default_factory=list)
    reference_area: float = float("nan")
    last_area: float = float("nan")
    seconds_per_step: float = float("nan")


def set_bn_mode(model: torch.nn.Module, bn: str) -> None:
    """Training mode, with the batch-norm layers in eval mode when ``bn`` is "frozen"."""
    model.train()
    if bn == "frozen":
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.eval()


def both_ways(model: PSMNet, anchor: torch.Tensor, secondary: torch.Tensor, guess: torch.Tensor,
              layout_pose: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> Dict[str, Dict[str, torch.Tensor]]:
    """PSMNet's output A-anchored (``ab``) and B-anchored (``ba``, the guess inverted), in one network run;
    ``layout_pose`` (A-anchored, B-anchored): the poses the layout branch uses instead of SP2's (the teacher's)."""
    n = anchor.shape[0]
    out = model(torch.cat([anchor, secondary]), torch.cat([secondary, anchor]),
                torch.cat([guess, pose2d.invert(guess)]),
                layout_pose=None if layout_pose is None else torch.cat(list(layout_pose)))
    return {"ab": {k: v[:n] for k, v in out.items()}, "ba": {k: v[n:] for k, v in out.items()}}


def probe_indices(n: int, k: int) -> List[int]:
    """``k`` pairs spread evenly over the set (all when it has fewer)."""
    if n <= k:
        return list(range(n))
    return sorted({int(round(i * (n - 1) / (k - 1))) for i in range(k)}) if k > 1 else [0]


@torch.no_grad()
def probe_area(model: PSMNet, data: UnlabeledSet, indices: List[int], batch: int = 4) -> float:
    """Mean predicted joint floor area (square camera heights) over the probe pairs, the model in eval mode."""
    was = model.training
    model.eval()
    areas = []
    for i in range(0, len(indices), batch):
        b = data.batch(indices[i:i + batch])
        out = model(b["anchor"], b["secondary"], b["pose_guess"])
        areas.append(floor_area(out["topdown_logits"], model.cfg.grid))
    model.train(was)
    return float(torch.cat(areas).mean())


def synthetic_dataset(spec: Optional[str], cfg: PSMNetConfig, augment: AugmentConfig, seed: int) -> PairDataset:
    """The labelled pairs mixed in: a folder the datasets package reads (pair cache, synthetic set), or None /
    "render" for pairs rendered on the fly from the training seeds, with the start's training augmentation."""
    if spec in (None, "", "render"):
        return build_dataset({"kind": "synthetic"}, cfg.equi_height, cfg.grid, augment=augment, seed=seed)
    return build_dataset({"path": str(spec)}, cfg.equi_height, cfg.grid, augment=augment, seed=seed)


def _augment_of(ck: Checkpoint) -> AugmentConfig:
    try:
        return AugmentConfig.from_dict(ck.metadata.get("augment"))
    except (TypeError, ValueError):
        return AugmentConfig()


def adapt(data: UnlabeledSet, start: Checkpoint | str | Path, paths: AdaptPaths, options: AdaptOptions,
          synthetic: Optional[str] = None, resume: bool = False, progress: bool = True,
          on_step: Optional[Callable[[int], None]] = None, describe: str = "") -> AdaptResult:
    """Run (or resume) an adaptation; writes ``paths.out`` (every ``checkpoint_every`` steps and at the end),
    ``paths.state`` and ``paths.log``, and the before/after picture at the end. ``on_step(done)`` is called
    after each step (tests use it to send a signal mid-run). AreaDriftError when the collapse check fires;
    the checkpoint last written (of weights that passed the check) is left as it is."""
    opt_ = options
    ck = start if isinstance(start, Checkpoint) else load_checkpoint(start)
    model = build_model_from_checkpoint(ck)
    cfg = model.cfg
    if cfg.single_view:
        raise ValueError(f"checkpoint {ck.path}: a single-view model has no pose to adapt; give a PSMNet checkpoint")
    start_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=opt_.lr)
    probes = probe_indices(len(data), opt_.probe_pairs)
    step0 = 0
    reference_area = float("nan")
    if resume and paths.state.is_file():
        state = torch.load(paths.state, map_location="cpu", weights_only=True)
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise ValueError(f"{paths.state}: not an adaptation state file ({STATE_FORMAT})")
        if PSMNetConfig.from_dict(state["model_config"]).to_dict() != cfg.to_dict():
            raise ValueError(f"{paths.state}: saved for another model config than checkpoint {ck.path}")
        saved = json.loads(state["options"])
        if saved != json.loads(json.dumps(opt_.resume_key())):
            diff = sorted(k for k in saved if saved.get(k) != opt_.resume_key().get(k))
            raise ValueError(f"{paths.state}: saved with other options ({', '.join(diff)}); resume with the options "
                             "the run was started with (only --steps may change)")
        if state.get("input") != describe:
            raise ValueError(f"{paths.state}: saved for input {state.get('input')!r}, not {describe!r}")
        start_state = state["start_model"]
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step0 = int(state["step"])
        reference_area = float(state["reference_area"])
        log.info("resuming from %s at step %d", paths.state, step0)
    elif resume:
        log.info("--resume: no %s yet, starting from step 0", paths.state)
    if not math.isfinite(reference_area):
        reference_area = probe_area(model, data, probes)
    pull_target = {n: start_state[n] for n, _ in model.named_parameters()}

    synth_ds = None
    n_synth = opt_.synthetic_batch
    if n_synth:
        synth_ds = synthetic_dataset(synthetic, cfg, _augment_of(ck), opt_.seed)
        if len(synth_ds) == 0:
            raise ValueError(f"synthetic data {synthetic}: no pairs")
    weights = opt_.weights
    targets = None
    if opt_.teacher or opt_.teacher_pose:
        # made from the starting weights (the state file's on a resume), so a resumed run makes the same ones
        targets = teacher_targets(data, replace(ck, state_dict=start_state), progress=progress)
    threshold = EstimatorOptions().mask_threshold

    paths.out.parent.mkdir(parents=True, exist_ok=True)
    if step0 and paths.log.is_file():  # drop lines logged after the state resumed from
        from ..experiments.train import read_log

        kept = [r for r in read_log(paths.log) if int(r.get("step", 0)) <= step0]
        atomic_write_text(paths.log, "".join(json.dumps(r) + "\n" for r in kept))
    elif not step0 and paths.log.is_file():
        paths.log.unlink()

    saved_at = [step0 if paths.out.is_file() else None]

    def kept() -> str:
        return (f"{paths.out} keeps the weights of step {saved_at[0]}" if saved_at[0] is not None
                else f"no checkpoint was written ({paths.out} does not exist)")

    def save(done: int) -> None:
        meta = {
            "step": done, "steps_planned": opt_.steps, "finished": done >= opt_.steps,
            "trainer": "psmnet_core.adapt", "adapted_from": str(ck.path), "adapted_from_note": ck.metadata.get("note", ""),
            "data": describe, "adapt": json.loads(json.dumps(asdict(opt_))),
            "synthetic": str(synthetic or "render") if n_synth else "none",
            "augment": ck.metadata.get("augment", {}), "trained_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        save_checkpoint(paths.out, cfg.to_dict(), model.state_dict(), meta)
        _atomic_torch_save({"format": STATE_FORMAT, "step": done, "model_config": cfg.to_dict(),
                            "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                            "start_model": start_state, "reference_area": reference_area,
                            "options": json.dumps(opt_.resume_key()), "input": describe}, paths.state)
        saved_at[0] = done

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=opt_.steps, initial=step0, desc="psmnet-adapt", unit="step", dynamic_ncols=True, file=sys.stderr)
    result = AdaptResult(step0, step0, opt_.steps, False, reference_area=reference_area)
    stopper = _StopOnSignal()
    t0, timed = time.perf_counter(), 0
    try:
        for step in range(step0, opt_.steps):
            torch.manual_seed(step_seed(opt_.seed, step, 0))
            set_bn_mode(model, opt_.bn)
            idx = [sample_key(step * opt_.batch_size + i, len(data), opt_.seed)[0] for i in range(opt_.batch_size)]
            b = data.batch(idx)
            tb = targets.take(idx) if targets is not None else None
            both = both_ways(model, b["anchor"], b["secondary"], b["pose_guess"],
                             (tb.pose[:, 0], tb.pose[:, 1]) if tb is not None and opt_.teacher else None)
            parts = unlabeled_losses(both, b["anchor"], b["secondary"], cfg.grid, weights, opt_.min_confidence,
                                     opt_.photometric_max_distance, cfg.loss_mu, opt_.gate_translation,
                                     opt_.gate_yaw_deg)
            if tb is not None:
                parts.update(teacher_losses(both, tb, weights, threshold, cfg.loss_mu))
            if synth_ds is not None:
                keys = [sample_key(step * n_synth + i, len(synth_ds), opt_.seed + 1) for i in range(n_synth)]
                sb = collate_pairs([synth_ds[k] for k in keys])
                out = model(sb["anchor"], sb["secondary"], sb["pose_guess"])
                parts["synthetic"] = psmnet_loss(out, sb, cfg)["total"]
            if opt_.weight_pull:
                parts["weight_pull"] = weight_pull_loss(model, pull_target)
            total = weighted_total(parts, weights, both["ab"]["pose"])
            if not torch.isfinite(total):
                raise AreaDriftError(f"step {step + 1}: the loss is not finite ({float(total)}); the run stops; "
                                     f"{kept()}")
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            if opt_.grad_clip:
                torch.nn.utils.clip_grad_norm_(params, opt_.grad_clip)
            optimizer.step()
            done = step + 1
            rec = {"step": done, "total": float(total.detach()), **{k: float(v.detach()) for k, v in parts.items()},
                   "floor_area": float(floor_area(both["ab"]["topdown_logits"].detach(), cfg.grid).mean())}
            if done % opt_.check_every == 0 or done == opt_.steps:
                area = probe_area(model, data, probes)
                rec["probe_area"] = area
                result.last_area = area
                lo, hi = reference_area / (1.0 + opt_.max_area_change), reference_area * (1.0 + opt_.max_area_change)
                if not lo <= area <= hi:
                    with open(paths.log, "a") as f:
                        f.write(json.dumps(rec) + "\n")
                    raise AreaDriftError(
                        f"step {done}: the predicted floor area of the {len(probes)} probe pair(s) drifted to "
                        f"{area:.2f} square camera heights from {reference_area:.2f} at the start (allowed "
                        f"{lo:.2f}..{hi:.2f}, --max-area-change {opt_.max_area_change:g}): the model is collapsing; "
                        f"the run stops; {kept()}. Try a lower --lr, more --synthetic-ratio, a stronger "
                        "--weight-pull or the --gate-yaw-deg / --gate-translation pose gate")
            with open(paths.log, "a") as f:
                f.write(json.dumps(rec) + "\n")
            result.history.append(rec)
            result.done = done
            timed += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix({k: f"{rec[k]:.3f}" for k in ("total", "cross_view", "cycle", "photometric") if k in rec})
            if on_step is not None:
                on_step(done)
            stop = stopper.requested
            if done % opt_.checkpoint_every == 0 or done == opt_.steps or stop:
                save(done)
            if stop:
                result.stopped = True
                log.info("stopped by a signal after step %d; state saved, continue with --resume", done)
                break
    finally:
        stopper.restore()
        if bar is not None:
            bar.close()
    if timed:
        result.seconds_per_step = (time.perf_counter() - t0) / timed
    if step0 >= opt_.steps and not paths.out.is_file():
        save(step0)
    if paths.pictures is not None and not result.stopped:
        from .pictures import before_after_picture

        try:
            before_after_picture(paths.pictures, data, probes, start_state, model.state_dict(), cfg)
        except Exception as exc:  # noqa: BLE001 - a picture is not worth the run
            log.warning("no before/after picture: %s: %s", type(exc).__name__, exc)
    model.eval()
    return result


__all__ = ["AdaptOptions", "AdaptPaths", "AdaptResult", "AreaDriftError", "adapt", "both_ways", "probe_area",
           "probe_indices"]
