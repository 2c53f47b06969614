"""``psmnet-train --config CONFIG.yaml [--resume]``: train PSMNet (or the single-view baseline).

- Adam, lr 1e-4, batch 6 by default (the paper); mixed precision on CUDA.
- Data order is a function of the step index (datasets/sampling.py) and every
  step reseeds torch from (seed, step, rank), so ``--resume`` continues exactly
  as an uninterrupted run would (model, optimiser and scaler state are saved).
- Multi-process: launch with ``torchrun --nproc_per_node N -m psmnet_core.train ...``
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
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

import numpy as np
import torch
import torch.distributed as dist
import yaml
from torch.utils.data import DataLoader

from .checkpoint import load_checkpoint, save_checkpoint
from .curves import curves_from_log, line_chart
from .atomic_io import atomic_open, atomic_write_text
from .viz import write_png
from .datasets import AugmentConfig, build_dataset, collate_pairs
from .datasets.augment import sample_pose_noise, units_per_metre_at
from .datasets.common import batch_to_device
from .datasets.sampling import StepBatchSampler
from .geometry import pose2d
from .model import PSMNet, PSMNetConfig, psmnet_loss
from .model.edges import widen_first_conv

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
    else is copied, so the new model starts out computing exactly what the checkpoint did."""
    a, b = init_cfg.network_dict(), cfg.network_dict()
    if a == b:
        return dict(state)
    # adding the channels: the checkpoint's edge_gain means nothing (it had no edge channels to scale)
    if not a["edge_channels"] and b["edge_channels"] and {**a, "edge_channels": True, "edge_gain": b["edge_gain"]} == b:
        return widen_first_conv(dict(state), dict(target))
    diff = sorted(k for k in b if a.get(k) != b[k])
    raise ValueError(f"{where}: its model config differs from this config's model section in "
                     + ", ".join(f"{k} (checkpoint {a.get(k)!r}, config {b[k]!r})" for k in diff)
                     + "; only the loss_* weights may differ, or edge_channels be added")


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


def _run(cfg: Mapping[str, Any], resume: bool, dd: Dist) -> Dict[str, Any]:
    t = cfg["train"]
    out_dir = Path(t["out_dir"])
    mcfg = PSMNetConfig.from_dict(dict(cfg["model"]))
    aug = AugmentConfig.from_dict(cfg["augment"])
    seed = int(t["seed"])
    steps = int(t["steps"])
    device = dd.device
    use_amp = bool(t["amp"]) and device.type == "cuda"

    train_ds = build_dataset(cfg["data"]["train"], mcfg.equi_height, mcfg.grid, augment=aug, seed=seed)
    val_ds = None
    if cfg["data"].get("val") and dd.main:
        val_spec = dict(cfg["data"]["val"])
        val_spec.setdefault("limit", t["val_pairs"])
        val_ds = build_dataset(val_spec, mcfg.equi_height, mcfg.grid, augment=None, seed=seed)

    torch.manual_seed(seed)  # same initial weights on every rank
    model = PSMNet(mcfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=float(t["lr"]), weight_decay=float(t["weight_decay"]))
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    start = 0
    resume_path = out_dir / "resume.pt"
    if resume and resume_path.is_file():
        state = torch.load(resume_path, map_location="cpu", weights_only=True)
        if state.get("format") != RESUME_FORMAT:
            raise ValueError(f"{resume_path}: not a training state file ({RESUME_FORMAT})")
        # through from_dict, so a state saved before a config field existed compares with its default
        if PSMNetConfig.from_dict(state["model_config"]).to_dict() != mcfg.to_dict():
            raise ValueError(f"{resume_path}: saved with another model config; resume with the config it was started with")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        scaler.load_state_dict(state["scaler"])
        start = int(state["step"])
        if dd.main:
            log.info("resuming from %s at step %d", resume_path, start)
    else:
        if resume and dd.main:
            log.info("--resume: no %s yet, starting from step 0", resume_path)
        if t["init_from"]:
            init = load_checkpoint(t["init_from"])
            model.load_state_dict(warm_start_state(PSMNetConfig.from_dict(init.config), mcfg, init.state_dict,
                                                   model.state_dict(), f"train.init_from {t['init_from']}"))
            if dd.main:
                log.info("initial weights from %s (%s)", t["init_from"], init.metadata.get("note", "no note"))

    net = model
    if dd.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )

    micro = int(t["micro_batches"])
    sampler = StepBatchSampler(len(train_ds), int(t["batch_size"]), start, steps, seed, dd.world, dd.rank, micro,
                               shuffle=len(train_ds) < 10**8)
    workers = int(t["workers"])
    loader = DataLoader(train_ds, batch_sampler=sampler, num_workers=workers, collate_fn=collate_pairs,
                        persistent_workers=workers > 0, pin_memory=device.type == "cuda",
                        prefetch_factor=4 if workers > 0 else None)
    val_loader = None
    if val_ds is not None:
        val_loader = DataLoader(val_ds, batch_size=int(t["val_batch_size"]), shuffle=False, num_workers=0,
                                collate_fn=collate_pairs)

    log_path, png_path = out_dir / "log.jsonl", out_dir / "curves.png"
    if dd.main:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.yaml").write_text(yaml.safe_dump(json.loads(json.dumps(cfg)), sort_keys=False))
        if start and log_path.is_file():  # drop lines logged after the state we resume from
            kept = [r for r in read_log(log_path) if int(r.get("step", 0)) <= start]
            atomic_write_text(log_path, "".join(json.dumps(r) + "\n" for r in kept))
        elif not start and log_path.is_file():
            log_path.unlink()

    def checkpoint(step: int, final: bool) -> None:
        if not dd.main:
            return
        meta = {
            "step": step,
            "steps_planned": steps,
            "finished": step >= steps,
            "data": describe_data(cfg),
            "batch_size": int(t["batch_size"]),
            "processes": dd.world,
            "augment": aug.to_dict(),
            "trained_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "trainer": "psmnet_core.train",
        }
        ck = out_dir / "checkpoints" / f"step_{step:07d}.pt"
        save_checkpoint(ck, mcfg.to_dict(), model.state_dict(), meta)
        save_checkpoint(out_dir / "last.pt", mcfg.to_dict(), model.state_dict(), meta)
        _atomic_torch_save(
            {"format": RESUME_FORMAT, "step": step, "model_config": mcfg.to_dict(), "model": model.state_dict(),
             "optimizer": opt.state_dict(), "scaler": scaler.state_dict()},
            out_dir / "resume.pt",
        )
        keep = int(t["keep_checkpoints"])
        if keep > 0:
            for old in sorted((out_dir / "checkpoints").glob("step_*.pt"))[:-keep]:
                old.unlink()

    bar = None
    if dd.main and t["progress"]:
        from tqdm import tqdm

        bar = tqdm(total=steps, initial=start, desc="train", dynamic_ncols=True, file=sys.stderr)

    net.train()
    history: List[Dict[str, float]] = []
    acc: Dict[str, List[float]] = {}
    it = iter(loader)
    stopper = _StopOnSignal()
    done = start
    t0 = time.time()
    step = start
    last_val: Dict[str, float] = {}
    for step in range(start, steps):
        torch.manual_seed(step_seed(seed, step, dd.rank))
        lr = lr_at(step, t)
        for g in opt.param_groups:
            g["lr"] = lr
        opt.zero_grad(set_to_none=True)
        parts: Dict[str, float] = {}
        for m in range(micro):
            batch = batch_to_device(next(it), device)
            sync_ctx = net.no_sync() if (dd.world > 1 and m < micro - 1) else contextlib.nullcontext()
            with sync_ctx:
                with torch.autocast(device_type=device.type, dtype=torch.float16, enabled=use_amp):
                    lp = nudged_true_pose(batch, t) if t["layout_pose"] == "ground_truth" and not mcfg.single_view else None
                    out = forward(net, batch, mcfg.single_view, lp)
                    losses = psmnet_loss({k: v.float() for k, v in out.items()}, loss_batch(batch, mcfg.single_view), mcfg)
                scaler.scale(losses["total"] / micro).backward()
            for k, v in losses.items():
                parts[k] = parts.get(k, 0.0) + float(v.detach()) / micro
        if float(t["grad_clip"]) > 0:
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(model.parameters(), float(t["grad_clip"]))
        scaler.step(opt)
        scaler.update()
        parts = dd.mean(parts)
        history.append(parts)
        for k, v in parts.items():
            acc.setdefault(k, []).append(v)
        done = step + 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix({k: f"{parts[k]:.3f}" for k in ("total", "layout", "pose") if k in parts})
        if dd.main and (done % int(t["log_every"]) == 0 or done == steps):
            rec = {"kind": "train", "step": done, "lr": lr, "time_s": round(time.time() - t0, 2),
                   **{k: float(np.mean(v)) for k, v in acc.items()}}
            acc = {}
            with open(log_path, "a") as f:
                f.write(json.dumps(rec) + "\n")
        if val_loader is not None and (done % int(t["val_every"]) == 0 or done == steps):
            last_val = validate(model, val_loader, mcfg, aug, seed + 1, device, t["layout_pose"])
            with open(log_path, "a") as f:
                f.write(json.dumps({"kind": "val", "step": done, **last_val}) + "\n")
            if bar is not None:
                bar.write(f"step {done}: " + ", ".join(f"{k} {v:.4g}" for k, v in last_val.items()))
        if dd.main and (done % int(t["log_every"]) == 0 or done == steps):
            try:
                plot_log(log_path, png_path)
            except Exception as exc:  # noqa: BLE001 - a plot must never stop training
                log.warning("could not draw %s: %s", png_path, exc)
        stop = stopper.requested if dd.world == 1 else dd.mean({"stop": float(stopper.requested)})["stop"] > 0
        if done % int(t["checkpoint_every"]) == 0 or done == steps or stop:
            checkpoint(done, done == steps)
        dd.barrier()
        if stop:
            if dd.main:
                log.info("stopped by a signal after step %d; state saved, continue with --resume", done)
            break
    stopper.restore()
    if bar is not None:
        bar.close()
    return {"steps": steps, "start": start, "done": done if steps > start else start, "history": history,
            "val": last_val, "out_dir": str(out_dir)}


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
    from .checkpoint import build_model_from_checkpoint, load_checkpoint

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
