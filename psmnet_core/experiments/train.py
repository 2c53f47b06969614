"""``psmnet-train --config CONFIG.yaml [--resume]``: train PSMNet (or the single-view baseline).

- Adam, lr 1e-4, batch 6 by default (the paper); mixed precision on CUDA.
- Data order is a function of the step index (datasets/sampling.py) and every
  step reseeds torch from (seed, step, rank), so ``--resume`` continues exactly
  as an uninterrupted run would (model, optimiser and scaler state are saved).
- Multi-process: launch with ``torchrun --nproc_per_node N -m psmnet_core.experiments.train ...``
  (gloo on CPU, nccl on CUDA); each process takes its share of every global
  batch. ``train.micro_batches`` splits a process's share into gradient-
  accumulation chunks, so one process can reproduce an N-process run exactly.
- Writes ``OUT/log.jsonl`` (one JSON line per logged step and per validation),
  ``OUT/curves.png``, ``OUT/checkpoints/step_XXXXXXX.pt`` (deployable model
  checkpoints, psmnet_core.checkpoint), ``OUT/last.pt`` and ``OUT/resume.pt``.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import json
import logging
import math
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Tuple

import numpy as np
import torch
import torch.distributed as dist
import yaml
from torch.utils.data import DataLoader

from ..checkpoint import load_checkpoint, save_checkpoint
from .curves import curves_from_log, line_chart
from ..atomic_io import atomic_open, atomic_write_text
from ..viz import write_png
from ..datasets import AugmentConfig, PairDataset, build_dataset, collate_pairs
from ..datasets.augment import sample_pose_noise, units_per_metre_at
from ..datasets.common import batch_to_device
from ..datasets.sampling import StepBatchSampler
from ..geometry import pose2d
from ..model import PSMNet, PSMNetConfig, psmnet_loss
from ..model.edges import widen_first_conv
from ..model.pose_head import resize_flat_layers

log = logging.getLogger("psmnet.train")

RESUME_FORMAT = "psmnet-train-state-1"

DEFAULTS: Dict[str, Any] = {
    "model": {},
    "data": {"train": {"kind": "synthetic"}, "val": None},
    "augment": {},
    "train": {
        "out_dir": "runs/psmnet",
        "steps": 1000,
        "batch_size": 6,
        "micro_batches": 1,
        "lr": 1e-4,
        "lr_schedule": "constant",  # or "cosine" (to lr_min at the last step)
        "lr_min": 1e-6,
        # cosine only: hold lr until this step, then decay; lets a constant-lr run be continued with a decay
        "lr_decay_start": 0,
        "warmup_steps": 0,
        "weight_decay": 0.0,
        "grad_clip": 0.0,  # 0: off
        "amp": True,  # only on CUDA
        "seed": 0,
        "threads": 0,  # torch.set_num_threads; 0 leaves torch's default
        "workers": 0,
        "device": "auto",
        "log_every": 10,
        "val_every": 500,
        "val_pairs": 64,
        "val_batch_size": 8,
        "checkpoint_every": 200,
        "keep_checkpoints": 3,
        "progress": True,
        # warm start: weights of this checkpoint (e.g. a shipped model) when there is no resume state;
        # the optimiser and the data order start afresh, so this is not an exact resume
        "init_from": None,
        # the pose PSMNet's layout branch is trained through: "refined" (SP2's output, as in the paper) or
        # "ground_truth" (the true pose, nudged by the small error of the refined pose at inference, so the layout
        # learns to use B's features the way it gets them after sp2+align or with a known pose)
        "layout_pose": "refined",
        "layout_pose_noise_m": 0.1,  # "ground_truth" only: std of the nudge per axis, metres
        "layout_pose_noise_deg": 2.0,  # ... and in yaw, degrees
        "layout_pose_exact_probability": 0.25,  # ... share of samples with no nudge (a pose known exactly)
    },
}

LAYOUT_POSES = ("refined", "ground_truth")  # a plain `true` would read as a YAML boolean


# ---- configuration ---------------------------------------------------------------------------------


def _merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> Dict[str, Any]:
    out = copy.deepcopy(dict(base))
    for k, v in (over or {}).items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def load_config(path: Path | str) -> Dict[str, Any]:
    """Read a training YAML and fill in the defaults; unknown ``train`` keys are an error."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"training config {path} not found")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ValueError(f"training config {path}: not valid YAML ({exc})") from None
    if not isinstance(raw, dict):
        raise ValueError(f"training config {path}: expected a mapping at the top level")
    return resolve_config(raw, str(path))


def resolve_config(raw: Mapping[str, Any], where: str = "config") -> Dict[str, Any]:
    unknown = sorted(set(raw) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"{where}: unknown section(s) {unknown}; expected {sorted(DEFAULTS)}")
    bad = sorted(set((raw.get("train") or {})) - set(DEFAULTS["train"]))
    if bad:
        raise ValueError(f"{where}: unknown train option(s) {bad}; known: {sorted(DEFAULTS['train'])}")
    cfg = _merge(DEFAULTS, raw)
    t = cfg["train"]
    if t["layout_pose"] not in LAYOUT_POSES:
        raise ValueError(f"{where}: train.layout_pose must be one of {LAYOUT_POSES}, got {t['layout_pose']!r}")
    for k in ("layout_pose_noise_m", "layout_pose_noise_deg", "layout_pose_exact_probability"):
        v = t[k]
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0 or (
                k.endswith("probability") and v > 1):
            raise ValueError(f"{where}: train.{k} must be a number >= 0{' and <= 1' if k.endswith('probability') else ''}, got {v!r}")
    PSMNetConfig.from_dict(dict(cfg["model"]))  # validates early, with the model's own message
    AugmentConfig.from_dict(cfg["augment"])
    return cfg


# ---- distributed -----------------------------------------------------------------------------------


class Dist:
    """Rank, world size and device of this process (torchrun sets RANK / WORLD_SIZE / LOCAL_RANK)."""

    def __init__(self, device: str = "auto"):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        if device == "cuda" and self.world > 1:
            device = f"cuda:{self.local_rank}"
            torch.cuda.set_device(self.local_rank)
        self.device = torch.device(device)
        self.initialised = False
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
            self.initialised = True

    @property
    def main(self) -> bool:
        return self.rank == 0

    def mean(self, values: Dict[str, float]) -> Dict[str, float]:
        if self.world == 1 or not values:
            return values
        keys = sorted(values)
        t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return {k: float(v) / self.world for k, v in zip(keys, t.tolist())}

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def close(self) -> None:
        if self.initialised and dist.is_initialized():
            dist.destroy_process_group()


# ---- helpers ---------------------------------------------------------------------------------------


def lr_at(step: int, t: Mapping[str, Any]) -> float:
    base = float(t["lr"])
    warm = int(t["warmup_steps"])
    if warm and step < warm:
        return base * (step + 1) / warm
    if t["lr_schedule"] == "cosine":
        start = max(warm, int(t.get("lr_decay_start", 0)))
        if step < start:
            return base
        total = max(1, int(t["steps"]) - start)
        frac = min(1.0, (step - start) / total)
        return float(t["lr_min"]) + 0.5 * (base - float(t["lr_min"])) * (1.0 + math.cos(math.pi * frac))
    if t["lr_schedule"] != "constant":
        raise ValueError(f"train.lr_schedule must be 'constant' or 'cosine', got {t['lr_schedule']!r}")
    return base


def step_seed(seed: int, step: int, rank: int) -> int:
    return int(np.random.default_rng([seed, step, rank, 104729]).integers(0, 2**62))


def loss_batch(batch: Dict[str, Any], single_view: bool) -> Dict[str, Any]:
    """The loss targets: a single-view model learns the anchor's own visible layout, PSMNet the joint one."""
    if single_view:
        return {**batch, "topdown_mask": batch["topdown_mask_anchor"]}
    return batch


def forward(model: torch.nn.Module, batch: Dict[str, Any], single_view: bool,
            layout_pose: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
    if single_view:
        return model(batch["anchor"])
    return model(batch["anchor"], batch["secondary"], batch["pose_guess"], layout_pose=layout_pose)


def nudged_true_pose(batch: Dict[str, Any], t: Mapping[str, Any]) -> torch.Tensor:
    """``train.layout_pose: ground_truth``: the true pose plus Gaussian noise of ``layout_pose_noise_m`` / ``_deg`` per
    axis, none for a share ``layout_pose_exact_probability`` of the samples. Drawn from torch's global
    generator, which the loop seeds per step and rank, so a resumed run draws the same."""
    true = batch["pose_true"].float()
    n, device = true.shape[0], true.device
    sd = torch.tensor([float(t["layout_pose_noise_m"])] * 2 + [math.radians(float(t["layout_pose_noise_deg"]))])
    noise = torch.randn(n, 3) * sd
    noise[:, :2] *= torch.tensor([units_per_metre_at(float(c)) for c in batch["camera_height"]])[:, None]
    noise[torch.rand(n) < float(t["layout_pose_exact_probability"])] = 0.0
    return pose2d.add_delta(true, noise.to(device))


def warm_start_state(init_cfg: PSMNetConfig, cfg: PSMNetConfig, state: Mapping[str, torch.Tensor],
                     target: Mapping[str, torch.Tensor], where: str = "train.init_from") -> Dict[str, torch.Tensor]:
    """``train.init_from``: the weights of a checkpoint of config ``init_cfg``, fitted to a model of config ``cfg``.

    The two configs must be equal except for the ``loss_*`` weights, or except that ``cfg`` adds the
    edge channels (with any ``edge_gain``): the first convolution then gets their input channels zero-initialised and everything
    else is copied, so the new model starts out computing exactly what the checkpoint did. ``cfg`` may also
    take larger inputs (``equi_height`` and ``topdown_size`` each a whole multiple of the checkpoint's): the
    network is convolutional and keeps every weight, but for SP2's two fully connected layers, which are
    spread over the larger grid (``pose_head.resize_flat_layers``)."""
    a, b = init_cfg.network_dict(), cfg.network_dict()
    sizes = ("equi_height", "topdown_size")
    larger = all(b[k] % a[k] == 0 and b[k] >= a[k] for k in sizes) and any(b[k] != a[k] for k in sizes)
    if larger:  # the same network at a larger size; every other field is checked below before a weight moves
        a = {**a, **{k: b[k] for k in sizes}}
    # adding the channels: the checkpoint's edge_gain means nothing (it had no edge channels to scale)
    widen = not a["edge_channels"] and b["edge_channels"] and {**a, "edge_channels": True, "edge_gain": b["edge_gain"]} == b
    if a == b or widen:
        state = dict(state)
        if larger:
            try:
                state = resize_flat_layers(state, dict(target))
            except ValueError as exc:  # e.g. SP2 at 1/16, whose last grid does not grow with every size
                raise ValueError(f"{where}: cannot warm-start {init_cfg.equi_height} x {init_cfg.topdown_size} -> "
                                 f"{cfg.equi_height} x {cfg.topdown_size} (equi_height x topdown_size): {exc}") from exc
        return widen_first_conv(state, dict(target)) if widen else state
    diff = sorted(k for k in b if a.get(k) != b[k])
    raise ValueError(f"{where}: its model config differs from this config's model section in "
                     + ", ".join(f"{k} (checkpoint {a.get(k)!r}, config {b[k]!r})" for k in diff)
                     + "; only the loss_* weights may differ, edge_channels be added, or equi_height and "
                     "topdown_size grow by whole multiples")


def _atomic_torch_save(obj: Any, path: Path) -> None:
    with atomic_open(path, "wb", fsync=True) as f:
        torch.save(obj, f)


def read_log(path: Path) -> List[Dict[str, Any]]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line cut by an interruption
    return out


def plot_log(log_path: Path, png_path: Path) -> None:
    recs = read_log(log_path)
    train = [r for r in recs if r.get("kind") == "train"]
    val = [r for r in recs if r.get("kind") == "val"]
    loss_keys = [k for k in ("total", "layout", "pose", "equi_ce", "topdown_ce") if any(k in r for r in train)]
    panels = [("training losses", curves_from_log(train, loss_keys))]
    val_keys = [k for k in ("topdown_iou",) if any(k in r for r in val)]
    panels.append(("validation top-down IoU", curves_from_log(val, val_keys)))
    pose_keys = [k for k in ("trans_err_m_refined", "trans_err_m_guess", "rot_err_deg_refined", "rot_err_deg_guess")
                 if any(k in r for r in val)]
    if pose_keys:
        panels.append(("validation pose error (median)", curves_from_log(val, pose_keys)))
    write_png(png_path, line_chart(panels, x_label="step", log_y=(True, False, True)))


def val_guess(pose_true: np.ndarray, camera_height: float, index: int, seed: int, aug: AugmentConfig) -> np.ndarray:
    """A fixed noisy guess per validation pair (same noise model as training)."""
    rng = np.random.default_rng([seed, index, 31337])
    noise = sample_pose_noise(rng, aug.noise_translation_m, math.radians(aug.noise_rotation_deg))
    s = units_per_metre_at(camera_height)
    return pose2d.add_delta(pose_true, noise * np.array([s, s, 1.0]))


@torch.no_grad()
def validate(model: torch.nn.Module, loader: DataLoader, mcfg: PSMNetConfig, aug: AugmentConfig, seed: int,
             device: torch.device, layout_pose: str = "refined") -> Dict[str, float]:
    """Mean loss, mean top-down mask IoU (threshold 0.5) and median pose errors before/after refinement.
    ``layout_pose`` "ground_truth": the layout goes through the exact true pose (training nudges it)."""
    was_training = model.training
    model.eval()
    ious, losses, tg, tr, rg, rr = [], [], [], [], [], []
    index = 0
    for batch in loader:
        n = batch["anchor"].shape[0]
        guesses = [val_guess(batch["pose_true"][i].double().numpy(), batch["camera_height"][i], index + i, seed, aug)
                   for i in range(n)]
        batch["pose_guess"] = torch.as_tensor(np.stack(guesses), dtype=torch.float32)
        b = batch_to_device(batch, device)
        out = forward(model, b, mcfg.single_view, b["pose_true"].float() if layout_pose == "ground_truth" else None)
        b = loss_batch(b, mcfg.single_view)
        losses.append(float(psmnet_loss(out, b, mcfg)["total"]))
        pred = out["topdown_logits"].float() > 0
        gt = b["topdown_mask"] > 0.5
        inter = (pred & gt).flatten(1).sum(1).float()
        union = (pred | gt).flatten(1).sum(1).float().clamp_min(1)
        ious.extend((inter / union).tolist())
        if "pose" in out:
            h = torch.tensor([1.0 / units_per_metre_at(c) for c in batch["camera_height"]], device=device)
            for pose, tl, rl in ((b["pose_guess"], tg, rg), (out["pose"].float(), tr, rr)):
                t, r = pose2d.pose_error(pose.double(), b["pose_true"].double())
                tl.extend((t * h).tolist())
                rl.extend(r.tolist())
        index += n
    model.train(was_training)
    res = {"val_loss": float(np.mean(losses)), "topdown_iou": float(np.mean(ious)), "pairs": index}
    if tr:
        res.update(trans_err_m_guess=float(np.median(tg)), trans_err_m_refined=float(np.median(tr)),
                   rot_err_deg_guess=float(np.median(rg)), rot_err_deg_refined=float(np.median(rr)))
    return res


def describe_data(cfg: Mapping[str, Any]) -> str:
    spec = dict(cfg["data"]["train"])
    return ", ".join(f"{k}={v}" for k, v in sorted(spec.items()) if k != "synth")


# ---- the loop --------------------------------------------------------------------------------------


def run(cfg: Mapping[str, Any], resume: bool = False) -> Dict[str, Any]:
    """Train with a resolved config (see :func:`resolve_config`); returns a summary dict."""
    t = cfg["train"]
    if int(t["threads"]) > 0:
        torch.set_num_threads(int(t["threads"]))
    dd = Dist(str(t["device"]))
    try:
        return _run(cfg, resume, dd)
    finally:
        dd.close()


@dataclass(frozen=True)
class _Setup:
    """What every phase of one run reads: the resolved config, its parsed parts and this process's place."""

    cfg: Mapping[str, Any]
    dd: Dist
    mcfg: PSMNetConfig
    aug: AugmentConfig
    out_dir: Path
    seed: int
    steps: int
    micro: int
    use_amp: bool

    @property
    def t(self) -> Mapping[str, Any]:
        return self.cfg["train"]

    @property
    def device(self) -> torch.device:
        return self.dd.device

    @property
    def log_path(self) -> Path:
        return self.out_dir / "log.jsonl"

    @property
    def resume_path(self) -> Path:
        return self.out_dir / "resume.pt"


@dataclass
class _TrainState:
    """The model and what steps it: ``net`` is ``model`` itself or its DDP wrapper."""

    model: PSMNet
    opt: torch.optim.Optimizer
    scaler: torch.amp.GradScaler
    net: torch.nn.Module
    start: int = 0  # the step this run begins at (> 0 after a resume)


def _setup(cfg: Mapping[str, Any], dd: Dist) -> _Setup:
    t = cfg["train"]
    return _Setup(cfg=cfg, dd=dd, mcfg=PSMNetConfig.from_dict(dict(cfg["model"])),
                  aug=AugmentConfig.from_dict(cfg["augment"]), out_dir=Path(t["out_dir"]), seed=int(t["seed"]),
                  steps=int(t["steps"]), micro=int(t["micro_batches"]),
                  use_amp=bool(t["amp"]) and dd.device.type == "cuda")


def _build_datasets(s: _Setup) -> Tuple[PairDataset, Optional[PairDataset]]:
    """The training set and, on the main process only, the validation set (or None)."""
    train_ds = build_dataset(s.cfg["data"]["train"], s.mcfg.equi_height, s.mcfg.grid, augment=s.aug, seed=s.seed)
    val_ds = None
    if s.cfg["data"].get("val") and s.dd.main:
        val_spec = dict(s.cfg["data"]["val"])
        val_spec.setdefault("limit", s.t["val_pairs"])
        val_ds = build_dataset(val_spec, s.mcfg.equi_height, s.mcfg.grid, augment=None, seed=s.seed)
    return train_ds, val_ds


def _build_train_state(s: _Setup) -> _TrainState:
    """Fresh model, Adam and AMP scaler; the seed makes the initial weights the same on every rank."""
    torch.manual_seed(s.seed)
    model = PSMNet(s.mcfg).to(s.device)
    opt = torch.optim.Adam(model.parameters(), lr=float(s.t["lr"]), weight_decay=float(s.t["weight_decay"]))
    scaler = torch.amp.GradScaler("cuda", enabled=s.use_amp)
    return _TrainState(model=model, opt=opt, scaler=scaler, net=model)


def _load_resume_state(s: _Setup, tr: _TrainState) -> None:
    """``--resume``: model, optimiser, scaler and step from ``OUT/resume.pt`` (exact continuation)."""
    state = torch.load(s.resume_path, map_location="cpu", weights_only=True)
    if state.get("format") != RESUME_FORMAT:
        raise ValueError(f"{s.resume_path}: not a training state file ({RESUME_FORMAT})")
    # through from_dict, so a state saved before a config field existed compares with its default
    if PSMNetConfig.from_dict(state["model_config"]).to_dict() != s.mcfg.to_dict():
        raise ValueError(f"{s.resume_path}: saved with another model config; "
                         "resume with the config it was started with")
    tr.model.load_state_dict(state["model"])
    tr.opt.load_state_dict(state["optimizer"])
    tr.scaler.load_state_dict(state["scaler"])
    tr.start = int(state["step"])
    if s.dd.main:
        log.info("resuming from %s at step %d", s.resume_path, tr.start)


def _warm_start(s: _Setup, tr: _TrainState) -> None:
    """``train.init_from``: the checkpoint's weights only; optimiser and data order start afresh."""
    src = s.t["init_from"]
    init = load_checkpoint(src)
    tr.model.load_state_dict(warm_start_state(PSMNetConfig.from_dict(init.config), s.mcfg, init.state_dict,
                                              tr.model.state_dict(), f"train.init_from {src}"))
    if s.dd.main:
        log.info("initial weights from %s (%s)", src, init.metadata.get("note", "no note"))


def _initialise(s: _Setup, tr: _TrainState, resume: bool) -> None:
    """The saved state when resuming and there is one, else ``init_from`` if set, else the fresh weights."""
    if resume and s.resume_path.is_file():
        _load_resume_state(s, tr)
        return
    if resume and s.dd.main:
        log.info("--resume: no %s yet, starting from step 0", s.resume_path)
    if s.t["init_from"]:
        _warm_start(s, tr)


def _wrap_distributed(s: _Setup, tr: _TrainState) -> None:
    if s.dd.world > 1:
        tr.net = torch.nn.parallel.DistributedDataParallel(
            tr.model, device_ids=[s.device.index] if s.device.type == "cuda" else None
        )


def _build_loaders(s: _Setup, train_ds: PairDataset, val_ds: Optional[PairDataset],
                   start: int) -> Tuple[DataLoader, Optional[DataLoader]]:
    """The training loader draws the batches of steps ``start`` .. ``steps`` (order fixed by the step index)."""
    t = s.t
    sampler = StepBatchSampler(len(train_ds), int(t["batch_size"]), start, s.steps, s.seed, s.dd.world, s.dd.rank,
                               s.micro, shuffle=len(train_ds) < 10**8)
    workers = int(t["workers"])
    loader = DataLoader(train_ds, batch_sampler=sampler, num_workers=workers, collate_fn=collate_pairs,
                        persistent_workers=workers > 0, pin_memory=s.device.type == "cuda",
                        prefetch_factor=4 if workers > 0 else None)
    val_loader = None
    if val_ds is not None:
        val_loader = DataLoader(val_ds, batch_size=int(t["val_batch_size"]), shuffle=False, num_workers=0,
                                collate_fn=collate_pairs)
    return loader, val_loader


def _prepare_out_dir(s: _Setup, start: int) -> None:
    """Main process: write ``config.yaml``; keep the log up to ``start`` when resuming, else start it afresh."""
    if not s.dd.main:
        return
    s.out_dir.mkdir(parents=True, exist_ok=True)
    (s.out_dir / "config.yaml").write_text(yaml.safe_dump(json.loads(json.dumps(s.cfg)), sort_keys=False))
    if start and s.log_path.is_file():  # drop lines logged after the state we resume from
        kept = [r for r in read_log(s.log_path) if int(r.get("step", 0)) <= start]
        atomic_write_text(s.log_path, "".join(json.dumps(r) + "\n" for r in kept))
    elif not start and s.log_path.is_file():
        s.log_path.unlink()


def _write_checkpoint(s: _Setup, tr: _TrainState, step: int) -> None:
    """Main process: the model checkpoint of ``step``, ``last.pt``, ``resume.pt``; drop the oldest checkpoints."""
    if not s.dd.main:
        return
    t, out_dir = s.t, s.out_dir
    meta = {
        "step": step,
        "steps_planned": s.steps,
        "finished": step >= s.steps,
        "data": describe_data(s.cfg),
        "batch_size": int(t["batch_size"]),
        "processes": s.dd.world,
        "augment": s.aug.to_dict(),
        "trained_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "trainer": "psmnet_core.experiments.train",
    }
    ck = out_dir / "checkpoints" / f"step_{step:07d}.pt"
    save_checkpoint(ck, s.mcfg.to_dict(), tr.model.state_dict(), meta)
    save_checkpoint(out_dir / "last.pt", s.mcfg.to_dict(), tr.model.state_dict(), meta)
    _atomic_torch_save(
        {"format": RESUME_FORMAT, "step": step, "model_config": s.mcfg.to_dict(), "model": tr.model.state_dict(),
         "optimizer": tr.opt.state_dict(), "scaler": tr.scaler.state_dict()},
        s.resume_path,
    )
    keep = int(t["keep_checkpoints"])
    if keep > 0:
        for old in sorted((out_dir / "checkpoints").glob("step_*.pt"))[:-keep]:
            old.unlink()


def _train_step(s: _Setup, tr: _TrainState, batches: Iterator[Dict[str, Any]],
                step: int) -> Tuple[float, Dict[str, float]]:
    """One optimiser step over ``micro`` accumulation chunks; returns (lr, loss parts averaged over the ranks)."""
    t, device, mcfg, micro = s.t, s.device, s.mcfg, s.micro
    torch.manual_seed(step_seed(s.seed, step, s.dd.rank))  # what a resumed run draws at this step too
    lr = lr_at(step, t)
    for g in tr.opt.param_groups:
        g["lr"] = lr
    tr.opt.zero_grad(set_to_none=True)
    parts: Dict[str, float] = {}
    for m in range(micro):
        batch = batch_to_device(next(batches), device)
        # DDP: reduce the gradients once, on the last chunk
        sync_ctx = tr.net.no_sync() if (s.dd.world > 1 and m < micro - 1) else contextlib.nullcontext()
        with sync_ctx:
            with torch.autocast(device_type=device.type, dtype=torch.float16, enabled=s.use_amp):
                lp = nudged_true_pose(batch, t) if t["layout_pose"] == "ground_truth" and not mcfg.single_view else None
                out = forward(tr.net, batch, mcfg.single_view, lp)
                losses = psmnet_loss({k: v.float() for k, v in out.items()}, loss_batch(batch, mcfg.single_view), mcfg)
            tr.scaler.scale(losses["total"] / micro).backward()
        for k, v in losses.items():
            parts[k] = parts.get(k, 0.0) + float(v.detach()) / micro
    if float(t["grad_clip"]) > 0:
        tr.scaler.unscale_(tr.opt)
        torch.nn.utils.clip_grad_norm_(tr.model.parameters(), float(t["grad_clip"]))
    tr.scaler.step(tr.opt)
    tr.scaler.update()
    return lr, s.dd.mean(parts)


def _due(done: int, every: int, steps: int) -> bool:
    """Every ``every`` steps and at the last one."""
    return done % every == 0 or done == steps


def _append_log(path: Path, rec: Mapping[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(rec) + "\n")


def _validate_and_log(s: _Setup, tr: _TrainState, val_loader: DataLoader, done: int, bar: Any) -> Dict[str, float]:
    res = validate(tr.model, val_loader, s.mcfg, s.aug, s.seed + 1, s.device, s.t["layout_pose"])
    _append_log(s.log_path, {"kind": "val", "step": done, **res})
    if bar is not None:
        bar.write(f"step {done}: " + ", ".join(f"{k} {v:.4g}" for k, v in res.items()))
    return res


def _plot(s: _Setup) -> None:
    png_path = s.out_dir / "curves.png"
    try:
        plot_log(s.log_path, png_path)
    except Exception as exc:  # noqa: BLE001 - a plot must never stop training
        log.warning("could not draw %s: %s", png_path, exc)


def _progress_bar(s: _Setup, start: int) -> Any:
    if not (s.dd.main and s.t["progress"]):
        return None
    from tqdm import tqdm

    return tqdm(total=s.steps, initial=start, desc="train", dynamic_ncols=True, file=sys.stderr)


def _stop_requested(s: _Setup, stopper: "_StopOnSignal") -> bool:
    """A signal on any rank stops all of them after the same step."""
    if s.dd.world == 1:
        return stopper.requested
    return s.dd.mean({"stop": float(stopper.requested)})["stop"] > 0


def _loop(s: _Setup, tr: _TrainState, loader: DataLoader, val_loader: Optional[DataLoader]) -> Dict[str, Any]:
    """Steps ``start`` .. ``steps``: train, log, validate, plot, checkpoint; a signal saves the state and stops."""
    t, dd, start, steps = s.t, s.dd, tr.start, s.steps
    bar = _progress_bar(s, start)
    tr.net.train()
    history: List[Dict[str, float]] = []
    acc: Dict[str, List[float]] = {}  # loss parts since the last logged step
    batches = iter(loader)
    stopper = _StopOnSignal()
    done = start
    t0 = time.time()
    last_val: Dict[str, float] = {}
    for step in range(start, steps):
        lr, parts = _train_step(s, tr, batches, step)
        history.append(parts)
        for k, v in parts.items():
            acc.setdefault(k, []).append(v)
        done = step + 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix({k: f"{parts[k]:.3f}" for k in ("total", "layout", "pose") if k in parts})
        log_due = dd.main and _due(done, int(t["log_every"]), steps)
        if log_due:
            _append_log(s.log_path, {"kind": "train", "step": done, "lr": lr, "time_s": round(time.time() - t0, 2),
                                     **{k: float(np.mean(v)) for k, v in acc.items()}})
            acc = {}
        if val_loader is not None and _due(done, int(t["val_every"]), steps):
            last_val = _validate_and_log(s, tr, val_loader, done, bar)
        if log_due:
            _plot(s)
        stop = _stop_requested(s, stopper)
        if _due(done, int(t["checkpoint_every"]), steps) or stop:
            _write_checkpoint(s, tr, done)
        dd.barrier()
        if stop:
            if dd.main:
                log.info("stopped by a signal after step %d; state saved, continue with --resume", done)
            break
    stopper.restore()
    if bar is not None:
        bar.close()
    return {"steps": steps, "start": start, "done": done if steps > start else start, "history": history,
            "val": last_val, "out_dir": str(s.out_dir)}


def _run(cfg: Mapping[str, Any], resume: bool, dd: Dist) -> Dict[str, Any]:
    s = _setup(cfg, dd)
    train_ds, val_ds = _build_datasets(s)
    tr = _build_train_state(s)
    _initialise(s, tr, resume)
    _wrap_distributed(s, tr)
    loader, val_loader = _build_loaders(s, train_ds, val_ds, tr.start)
    _prepare_out_dir(s, tr.start)
    return _loop(s, tr, loader, val_loader)


class _StopOnSignal:
    """SIGTERM / SIGINT ask the loop to finish its step, save the state and stop (resumable)."""

    def __init__(self) -> None:
        self.requested = False
        self._old = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: leave signals alone
                pass

    def _handle(self, signum, frame) -> None:  # noqa: ARG002
        if self.requested:  # a second signal stops at once
            raise KeyboardInterrupt
        self.requested = True

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


MAX_SHIPPED_BYTES = 25_000_000


def export_checkpoint(src: Path | str, dst: Path | str, note: str = "", max_bytes: int = MAX_SHIPPED_BYTES) -> dict:
    """Copy a training checkpoint to a shipped-model path with a note in its metadata (atomic, size-checked)."""
    from ..checkpoint import build_model_from_checkpoint, load_checkpoint

    ck = load_checkpoint(src)
    build_model_from_checkpoint(ck)  # refuses weights this code cannot load
    meta = dict(ck.metadata)
    meta.update({"exported_from": str(src), "exported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
    if note:
        meta["note"] = note
    dst = Path(dst)
    save_checkpoint(dst, ck.config, ck.state_dict, meta)
    size = dst.stat().st_size
    if size > max_bytes:
        dst.unlink()
        raise ValueError(f"{dst}: {size} bytes is more than the {max_bytes} allowed for a shipped model")
    return meta


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="psmnet-train", description=__doc__.split("\n")[0])
    p.add_argument("--config", help="training YAML (see psmnet_core/configs/)")
    p.add_argument("--export", nargs=2, metavar=("CHECKPOINT", "DEST"),
                   help="instead of training: copy CHECKPOINT to DEST (e.g. psmnet_core/weights/) with --note")
    p.add_argument("--note", default="", help="text stored in the exported checkpoint's metadata")
    p.add_argument("--resume", action="store_true", help="continue from OUT/resume.pt when it exists")
    p.add_argument("--out", help="override train.out_dir")
    p.add_argument("--steps", type=int, help="override train.steps")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.export:
        try:
            meta = export_checkpoint(args.export[0], args.export[1], args.note)
        except (OSError, ValueError, RuntimeError) as exc:
            print(f"psmnet-train --export: {exc}", file=sys.stderr)
            return 2
        print(json.dumps(meta))
        return 0
    if not args.config:
        p.error("--config is required (or --export CHECKPOINT DEST)")
    try:
        cfg = load_config(args.config)
    except (FileNotFoundError, ValueError, TypeError) as exc:
        print(f"psmnet-train: {exc}", file=sys.stderr)
        return 2
    if args.out:
        cfg["train"]["out_dir"] = args.out
    if args.steps:
        cfg["train"]["steps"] = args.steps
    summary = run(cfg, resume=args.resume)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps({k: v for k, v in summary.items() if k != "history"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
