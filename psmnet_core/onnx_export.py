"""``psmnet-export``: PSMNet as ONNX graphs, and the ONNX Runtime model the estimator runs.

    psmnet-export CHECKPOINT --onnx OUT_DIR [--opset 17] [--quantize int8 [--calibration-pairs 16]]

A two-view model becomes two graphs, because the geometric pose refinement (numpy) sits between
them: ``pose.onnx`` (both panoramas and the guess -> SP2's pose, both views' floor logits and the
features the layout branch reuses) and ``layout.onnx`` (those features, the secondary panorama and
the pose to warp through -> the top-down floor logits). A single-view model is one graph,
``single_view.onnx``. Every graph has a dynamic batch and carries, in its metadata, the model
configuration, its hash, the input size and the top-down grid; :class:`OnnxPSMNet` refuses files
whose configuration differs from what it is asked to run. After export the graphs are run by ONNX
Runtime on a synthetic pair and compared with PyTorch; the largest difference is printed.

``--quantize int8`` writes the same two graphs (same names, inputs and outputs, so the ONNX Runtime
backend loads them unchanged) with their convolutions and matrix products in int8: ONNX Runtime's
static quantisation (QDQ format, per-channel int8 weights, uint8 activations), with activation
ranges calibrated on synthetic pairs of their own seeds (``CALIBRATION_SEED``, never a real tour).
Their metadata names the quantisation (``psmnet.quantization``); their check against PyTorch is
looser (``QUANT_TOL``). Dynamic quantisation is not offered: ONNX Runtime runs its integer
convolutions 3-4x slower than float32 on this network (docs/model.md).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from .atomic_io import current_umask
from .model.psmnet import PoseStageOutput

OPSET = 17  # grid_sample needs >= 16; 17 is what ONNX Runtime and TensorRT 8.6+ both run
POSE_FILE, LAYOUT_FILE, SINGLE_FILE = "pose.onnx", "layout.onnx", "single_view.onnx"
N_EQUI, N_ENC = 6, 5  # equirect decoder feature scales (1/32 .. 1/1), encoder feature strides
PARITY_TOL = 1e-3  # largest |ORT - torch| accepted after export, logits and pose (float32 graphs)
QUANT_MODES = ("int8",)
# int8 graphs: largest |pose difference| (camera heights, radians) and least fraction of floor pixels
# (equirect and top-down logits) on the same side of 0 as PyTorch's, on the synthetic check pair
QUANT_TOL = {"pose": 0.05, "floor_agreement": 0.98}
CALIBRATION_SEED = 3_000_000  # synthetic calibration pairs: seeds away from training, validation and tests
CALIBRATION_PAIRS = 16


class OnnxModelError(RuntimeError):
    """Missing, corrupt or mismatched ONNX files; the message names the file and what differs."""


def config_hash(cfg_dict: Dict[str, Any]) -> str:
    """sha256 of the model configuration as canonical JSON: what a graph and a checkpoint must share."""
    return hashlib.sha256(json.dumps(cfg_dict, sort_keys=True, default=list).encode()).hexdigest()


# -------------------------------------------------------------------------------------------------
# graph wrappers: flat tensors in and out, as ONNX wants them


HANDOVER = (["equi_feature_%d" % k for k in range(N_EQUI)] + ["anchor_topdown"]
            + ["anchor_topdown_feature_%d" % k for k in range(N_ENC)] + ["secondary_topdown_guess"]
            + ["secondary_topdown_guess_feature_%d" % k for k in range(N_ENC)])
POSE_OUTPUTS = ["equi_logits_anchor", "equi_logits_secondary", "pose", "pose_log_scale", "pose_guess_used"] + HANDOVER


def _flatten(st: PoseStageOutput) -> Tuple[torch.Tensor, ...]:
    return (st.equi_logits_anchor, st.equi_logits_secondary, st.pose, st.pose_log_scale, st.pose_guess,
            *st.equi_features, st.anchor_topdown, *st.anchor_topdown_features, st.secondary_topdown_guess,
            *st.secondary_topdown_guess_features)


def _unflatten(t: Sequence[torch.Tensor]) -> PoseStageOutput:
    e = 5
    return PoseStageOutput(t[0], t[1], t[2], t[3], t[4], list(t[e:e + N_EQUI]), t[e + N_EQUI],
                           list(t[e + N_EQUI + 1:e + N_EQUI + 1 + N_ENC]), t[e + N_EQUI + 1 + N_ENC],
                           list(t[e + N_EQUI + 2 + N_ENC:]))


class _PoseGraph(torch.nn.Module):
    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, anchor, secondary, pose_guess):
        return _flatten(self.model.pose_stage(anchor, secondary, pose_guess))


class _LayoutGraph(torch.nn.Module):
    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, secondary, layout_pose, *handover):
        dummy = secondary.new_zeros(secondary.shape[0], 3)
        stage = _unflatten([dummy, dummy, dummy, dummy, dummy, *handover])
        return self.model.layout_stage(stage, secondary, layout_pose)


class _SingleGraph(torch.nn.Module):
    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, anchor):
        out = self.model(anchor)
        return out["equi_logits_anchor"], out["topdown_logits"]


def _dynamic_axes(names_n: Sequence[str], names_2n: Sequence[str]) -> Dict[str, Dict[int, str]]:
    return {**{k: {0: "n"} for k in names_n}, **{k: {0: "n2"} for k in names_2n}}


def _export(module: torch.nn.Module, args: tuple, path: Path, inputs: List[str], outputs: List[str],
            axes: Dict[str, Dict[int, str]], opset: int, meta: Dict[str, str]) -> None:
    import onnx

    module.eval()  # export restores the wrapper's mode on the whole tree: it must be eval too
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # shape checks in the model trace to constants; the batch stays dynamic
        torch.onnx.export(module, args, str(path), dynamo=False, opset_version=opset, input_names=inputs,
                          output_names=outputs, dynamic_axes=axes, do_constant_folding=True)
    proto = onnx.load(str(path))
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))


def export_onnx(checkpoint: Union[str, os.PathLike, None], out_dir: Union[str, os.PathLike], opset: int = OPSET,
                check: bool = True, quantize: Optional[str] = None,
                calibration_pairs: int = CALIBRATION_PAIRS) -> Dict[str, Any]:
    """Export a checkpoint (None: the shipped PSMNet) to ``out_dir``; the folder appears whole or not at all.

    ``quantize="int8"``: the graphs in int8 (static quantisation calibrated on ``calibration_pairs``
    synthetic pairs). Returns {"files": [...], "max_abs_diff": {...}} (the parity check on a synthetic
    pair; for int8 graphs also the floor agreements, see :func:`parity`)."""
    if quantize is not None and quantize not in QUANT_MODES:
        raise ValueError(f"quantize must be one of {QUANT_MODES} or None, got {quantize!r}")
    if quantize is not None and int(calibration_pairs) < 1:
        raise ValueError(f"calibration_pairs must be at least 1, got {calibration_pairs}")
    from .checkpoint import build_model_from_checkpoint, load_checkpoint
    from .inference import DEFAULT_CHECKPOINT

    ckpt = load_checkpoint(checkpoint if checkpoint is not None else DEFAULT_CHECKPOINT)
    model = build_model_from_checkpoint(ckpt).eval()
    cfg = model.cfg
    cfg_dict = cfg.to_dict()
    meta = {"psmnet.config": json.dumps(cfg_dict, sort_keys=True, default=list),
            "psmnet.config_hash": config_hash(cfg_dict), "psmnet.equi_height": str(cfg.equi_height),
            "psmnet.topdown_size": str(cfg.topdown_size), "psmnet.topdown_fov_deg": str(cfg.topdown_fov_deg),
            "psmnet.opset": str(opset), "psmnet.checkpoint": str(ckpt.path or "")}
    out_dir = Path(out_dir)
    if out_dir.exists():
        raise OnnxModelError(f"{out_dir} already exists; choose a new folder (exports are never overwritten)")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}."))
    graphs = staging / "float32" if quantize else staging  # int8 graphs are made from float32 ones
    try:
        graphs.mkdir(exist_ok=True)
        a, b, g = _example_inputs(cfg)
        with torch.no_grad():
            if cfg.single_view:
                files = [SINGLE_FILE]
                _export(_SingleGraph(model), (a,), graphs / SINGLE_FILE, ["anchor"],
                        ["equi_logits_anchor", "topdown_logits"], _dynamic_axes(["anchor", "equi_logits_anchor",
                                                                                 "topdown_logits"], []),
                        opset, {**meta, "psmnet.stage": "single_view"})
            else:
                files = [POSE_FILE, LAYOUT_FILE]
                n_names = [k for k in POSE_OUTPUTS if not k.startswith("equi_feature")]
                _export(_PoseGraph(model), (a, b, g), graphs / POSE_FILE, ["anchor", "secondary", "pose_guess"],
                        POSE_OUTPUTS, _dynamic_axes(["anchor", "secondary", "pose_guess", *n_names],
                                                    [k for k in HANDOVER if k.startswith("equi_feature")]),
                        opset, {**meta, "psmnet.stage": "pose", "psmnet.handover": ",".join(HANDOVER)})
                handover = _flatten(model.pose_stage(a, b, g))[5:]
                layout_inputs = ["secondary", "layout_pose", *HANDOVER]
                _export(_LayoutGraph(model), (b, g, *handover), graphs / LAYOUT_FILE, layout_inputs,
                        ["topdown_logits"], _dynamic_axes(["secondary", "layout_pose", "topdown_logits",
                                                           *[k for k in HANDOVER if not k.startswith("equi_feature")]],
                                                          [k for k in HANDOVER if k.startswith("equi_feature")]),
                        opset, {**meta, "psmnet.stage": "layout", "psmnet.handover": ",".join(HANDOVER)})
        if quantize:
            quantize_graphs(graphs, staging, files, cfg, int(calibration_pairs))
            shutil.rmtree(graphs)
        diffs = parity(model, staging) if check else {}
        if check and quantize:
            bad = _quant_failures(diffs)
            if bad:
                raise OnnxModelError(f"the int8 graphs differ from PyTorch beyond {QUANT_TOL}: {bad} (all: {diffs})")
        elif check and max(diffs.values()) > PARITY_TOL:
            raise OnnxModelError(f"ONNX Runtime differs from PyTorch by up to {max(diffs.values()):.3g} "
                                 f"(tolerance {PARITY_TOL}): {diffs}")
        os.chmod(staging, 0o777 & ~current_umask())
        os.replace(staging, out_dir)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return {"files": [str(out_dir / f) for f in files], "max_abs_diff": diffs}


def _quant_failures(diffs: Dict[str, float]) -> Dict[str, float]:
    """The parity entries of int8 graphs outside QUANT_TOL."""
    bad = {k: v for k, v in diffs.items() if k.endswith("_agreement") and v < QUANT_TOL["floor_agreement"]}
    if diffs.get("pose", 0.0) > QUANT_TOL["pose"]:
        bad["pose"] = diffs["pose"]
    return bad


class _CalibrationFeeds:
    """ONNX Runtime's CalibrationDataReader protocol over a list of input dicts (numpy float32)."""

    def __init__(self, feeds: List[Dict[str, np.ndarray]]) -> None:
        self._it = iter(feeds)

    def get_next(self) -> Optional[Dict[str, np.ndarray]]:
        return next(self._it, None)


def calibration_feeds(cfg: Any, pairs: int) -> List[Dict[str, np.ndarray]]:
    """Inputs of the first graph (pose, or single view) for ``pairs`` synthetic pairs of seeds
    CALIBRATION_SEED.. at the model's input size, each with the paper's noisy pose guess."""
    from .inference import prepare_panorama
    from .synth import make_pair
    from .synth.export import pose_guess

    out = []
    for k in range(pairs):
        seed = CALIBRATION_SEED + k
        pair = make_pair(seed, width=2 * cfg.equi_height)
        h = pair.camera_height
        guess = pose_guess(seed, pair.pose)
        feed = {"anchor": prepare_panorama(pair.anchor_rgb, cfg.equi_height)[None].numpy()}
        if not cfg.single_view:
            feed["secondary"] = prepare_panorama(pair.secondary_rgb, cfg.equi_height)[None].numpy()
            feed["pose_guess"] = np.array([[guess[0] / h, guess[1] / h, guess[2]]], np.float32)
        out.append(feed)
    return out


def quantize_graphs(src: Path, dst: Path, files: Sequence[str], cfg: Any, pairs: int = CALIBRATION_PAIRS) -> None:
    """int8 versions of the float32 graphs ``files`` in ``src``, written to ``dst`` under the same names
    with the same metadata plus ``psmnet.quantization``. The layout graph is calibrated on what the
    float32 pose graph hands over for the same pairs (its SP2 pose as the pose to warp through)."""
    import onnx
    from onnxruntime.quantization import QuantFormat, QuantType, quant_pre_process, quantize_static

    feeds = calibration_feeds(cfg, pairs)
    if not cfg.single_view:
        sess, _ = _open_session(src / POSE_FILE, 1)
        names = [o.name for o in sess.get_outputs()]
        wanted = {i.name for i in _open_session(src / LAYOUT_FILE, 1)[0].get_inputs()}
        layout_feeds = []
        for f in feeds:
            out = dict(zip(names, sess.run(None, f)))
            full = {"secondary": f["secondary"], "layout_pose": out["pose"], **{k: out[k] for k in HANDOVER}}
            layout_feeds.append({k: v for k, v in full.items() if k in wanted})
    note = (f"int8 static QDQ (per-channel int8 weights, uint8 activations) of Conv, MatMul and Gemm; MinMax "
            f"calibration on {pairs} synthetic pairs, seeds {CALIBRATION_SEED}..{CALIBRATION_SEED + pairs - 1}")
    for name in files:
        meta = {p.key: p.value for p in onnx.load(str(src / name), load_external_data=False).metadata_props}
        pre = dst / f".{name}.pre"
        # shape inference and constant folding first, as ONNX Runtime's quantiser asks
        quant_pre_process(str(src / name), str(pre), skip_symbolic_shape=True)
        data = layout_feeds if name == LAYOUT_FILE else feeds
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            quantize_static(str(pre), str(dst / name), _CalibrationFeeds(data), quant_format=QuantFormat.QDQ,
                            per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            op_types_to_quantize=["Conv", "MatMul", "Gemm"])
        pre.unlink()
        proto = onnx.load(str(dst / name))
        del proto.metadata_props[:]
        for k, v in {**meta, "psmnet.quantization": note}.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = k, v
        onnx.save(proto, str(dst / name))


def _example_inputs(cfg: Any, batch: int = 2) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A real synthetic pair at the model's input size (batch copies with different guesses)."""
    from .inference import prepare_panorama
    from .synth import make_pair

    pair = make_pair(12345, width=2 * cfg.equi_height)
    a = prepare_panorama(pair.anchor_rgb, cfg.equi_height)[None].repeat(batch, 1, 1, 1)
    b = prepare_panorama(pair.secondary_rgb, cfg.equi_height)[None].repeat(batch, 1, 1, 1)
    h = pair.camera_height
    true = torch.tensor([pair.pose[0] / h, pair.pose[1] / h, pair.pose[2]], dtype=torch.float32)
    g = true[None].repeat(batch, 1) + torch.tensor([[0.0, 0.0, 0.0], [0.2, -0.1, 0.15]])[:batch]
    return a, b, g


def parity(model: torch.nn.Module, folder: Union[str, os.PathLike]) -> Dict[str, float]:
    """Largest |ONNX Runtime - PyTorch| per output on a synthetic pair (batch 2); for int8 graphs also
    ``*_agreement``: the fraction of logits on the same side of 0 (the floor masks the estimator uses)."""
    onnx_model = OnnxPSMNet(folder, expect_config=model.cfg.to_dict(), num_threads=1)
    a, b, g = _example_inputs(model.cfg)
    with torch.no_grad():
        if model.cfg.single_view:
            ref, got = model(a), onnx_model(a)
            pairs = {k: (ref[k], got[k]) for k in ("equi_logits_anchor", "topdown_logits")}
        else:
            st_ref, st_got = model.pose_stage(a, b, g), onnx_model.pose_stage(a, b, g)
            lay_ref = model.layout_stage(st_ref, b, st_ref.pose)
            lay_got = onnx_model.layout_stage(st_got, b, st_ref.pose)
            pairs = {"equi_logits_anchor": (st_ref.equi_logits_anchor, st_got.equi_logits_anchor),
                     "equi_logits_secondary": (st_ref.equi_logits_secondary, st_got.equi_logits_secondary),
                     "pose": (st_ref.pose, st_got.pose), "pose_log_scale": (st_ref.pose_log_scale, st_got.pose_log_scale),
                     "topdown_logits": (lay_ref, lay_got)}
    out = {k: float((r - o).abs().max()) for k, (r, o) in pairs.items()}
    if onnx_model.quantization:
        for k, (r, o) in pairs.items():
            if k.endswith("logits") or k.startswith("equi_logits"):
                out[f"{k}_agreement"] = float(((r > 0) == (o > 0)).float().mean())
    return out


# -------------------------------------------------------------------------------------------------
# the ONNX Runtime model


class OnnxPSMNet:
    """Exported graphs run by ONNX Runtime behind PSMNet's stage interface (``cfg``, ``pose_stage``,
    ``layout_stage``, and a single-view ``__call__``), so the estimator's code path is the same for both
    backends. ``expect_config``: refuse graphs of another configuration. ``num_threads``: ORT's intra-op
    threads (None: ORT's default)."""

    def __init__(self, folder: Union[str, os.PathLike], expect_config: Optional[Dict[str, Any]] = None,
                 num_threads: Optional[int] = None) -> None:
        from .model import PSMNetConfig

        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise OnnxModelError(f"ONNX folder {self.folder} does not exist; make it with "
                                 f"`psmnet-export CHECKPOINT --onnx {self.folder}`")
        single = (self.folder / SINGLE_FILE).is_file()
        names = [SINGLE_FILE] if single else [POSE_FILE, LAYOUT_FILE]
        self.sessions = {}
        configs = {}
        for name in names:
            sess, meta = _open_session(self.folder / name, num_threads)
            self.sessions[name] = sess
            configs[name] = meta
        hashes = {n: m.get("psmnet.config_hash") for n, m in configs.items()}
        if len(set(hashes.values())) != 1:
            raise OnnxModelError(f"{self.folder}: the graphs come from different models (config hashes {hashes})")
        meta = configs[names[0]]
        try:
            cfg_dict = json.loads(meta["psmnet.config"])
            self.cfg = PSMNetConfig.from_dict(cfg_dict)
        except (KeyError, ValueError, TypeError) as exc:
            raise OnnxModelError(f"{self.folder / names[0]}: no usable psmnet.config metadata ({exc}); "
                                 "export it with psmnet-export") from None
        if config_hash(cfg_dict) != meta.get("psmnet.config_hash"):
            raise OnnxModelError(f"{self.folder / names[0]}: its config does not match its config hash")
        # compared with the defaults of fields added since the export filled in, on both sides
        cfg_dict = self.cfg.to_dict()
        if expect_config is not None:
            expect_config = PSMNetConfig.from_dict(expect_config).to_dict()
        if expect_config is not None and config_hash(expect_config) != config_hash(cfg_dict):
            differ = sorted(k for k in set(cfg_dict) | set(expect_config) if cfg_dict.get(k) != expect_config.get(k))
            raise OnnxModelError(
                f"{self.folder}: the ONNX graphs hold another model configuration than expected; differing fields: "
                + ", ".join(f"{k} (ONNX {cfg_dict.get(k)!r}, expected {expect_config.get(k)!r})" for k in differ))
        self.grid = self.cfg.grid
        # None for float32 graphs; the quantisation note of int8 ones (psmnet-export --quantize)
        self.quantization: Optional[str] = meta.get("psmnet.quantization")

    # the estimator moves and switches its model; an ONNX model has nothing to move
    def to(self, device: Any) -> "OnnxPSMNet":
        if torch.device(device).type != "cpu":
            raise OnnxModelError("the ONNX Runtime backend runs on the CPU here (device must be 'cpu')")
        return self

    def eval(self) -> "OnnxPSMNet":
        return self

    def _run(self, name: str, feeds: Dict[str, torch.Tensor]) -> List[torch.Tensor]:
        sess = self.sessions[name]
        wanted = {i.name for i in sess.get_inputs()}
        arrays = {k: np.ascontiguousarray(v.detach().cpu().numpy(), dtype=np.float32) for k, v in feeds.items()
                  if k in wanted}
        return [torch.from_numpy(o) for o in sess.run(None, arrays)]

    def pose_stage(self, anchor: torch.Tensor, secondary: torch.Tensor, pose_guess: torch.Tensor) -> PoseStageOutput:
        out = self._run(POSE_FILE, {"anchor": anchor, "secondary": secondary, "pose_guess": pose_guess})
        return _unflatten(out)

    def layout_stage(self, stage: PoseStageOutput, secondary: torch.Tensor, layout_pose: torch.Tensor) -> torch.Tensor:
        handover = _flatten(stage)[5:]
        feeds = {"secondary": secondary, "layout_pose": layout_pose, **dict(zip(HANDOVER, handover))}
        return self._run(LAYOUT_FILE, feeds)[0]

    def __call__(self, anchor: torch.Tensor) -> Dict[str, torch.Tensor]:
        if not self.cfg.single_view:
            raise OnnxModelError("a two-view ONNX model runs through pose_stage and layout_stage")
        equi, topdown = self._run(SINGLE_FILE, {"anchor": anchor})
        return {"equi_logits_anchor": equi, "topdown_logits": topdown}


def _open_session(path: Path, num_threads: Optional[int]) -> Tuple[Any, Dict[str, str]]:
    try:
        import onnxruntime as ort
    except ImportError as exc:  # pragma: no cover - pinned in requirements.txt
        raise OnnxModelError(f"onnxruntime is not installed ({exc}); pip install -r requirements.txt") from None
    if not path.is_file():
        raise OnnxModelError(f"ONNX file {path} is missing; export the model with `psmnet-export CHECKPOINT "
                             f"--onnx {path.parent}`")
    opts = ort.SessionOptions()
    if num_threads:
        opts.intra_op_num_threads = int(num_threads)
        opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - ORT raises its own kinds for corrupt files
        raise OnnxModelError(f"ONNX file {path} cannot be loaded (corrupt or not ONNX): "
                             f"{type(exc).__name__}: {str(exc).splitlines()[0][:300]}") from None
    meta = dict(sess.get_modelmeta().custom_metadata_map)
    if "psmnet.config_hash" not in meta:
        raise OnnxModelError(f"ONNX file {path} has no psmnet metadata; it was not made by psmnet-export")
    return sess, meta


# -------------------------------------------------------------------------------------------------


def main(argv: Optional[Sequence[str]] = None) -> int:
    from .checkpoint import CheckpointError
    from .cli_io import OutputPathError, check_writable_dir, int_in, refuse_inputs

    ap = argparse.ArgumentParser(prog="psmnet-export", description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", nargs="?", default=None, help="checkpoint (default: the shipped PSMNet)")
    ap.add_argument("--onnx", type=Path, required=True, help="output folder (must not exist)")
    ap.add_argument("--opset", type=int_in(16, 21), default=OPSET, help=f"ONNX opset (default {OPSET})")
    ap.add_argument("--no-check", action="store_true", help="skip the ONNX Runtime vs PyTorch check")
    ap.add_argument("--quantize", choices=QUANT_MODES, default=None,
                    help="write int8 graphs (static quantisation calibrated on synthetic pairs)")
    ap.add_argument("--calibration-pairs", type=int_in(1, 1000), default=CALIBRATION_PAIRS,
                    help=f"synthetic pairs that calibrate --quantize (default {CALIBRATION_PAIRS})")
    args = ap.parse_args(argv)
    try:
        refuse_inputs([("--onnx", args.onnx)], [args.checkpoint] if args.checkpoint else [])
        check_writable_dir("--onnx", args.onnx.parent)
        res = export_onnx(args.checkpoint, args.onnx, args.opset, check=not args.no_check, quantize=args.quantize,
                          calibration_pairs=args.calibration_pairs)
    except (OnnxModelError, OutputPathError, CheckpointError, FileNotFoundError, ValueError) as exc:
        print(f"psmnet-export: error: {exc}", file=sys.stderr)
        return 2
    kind = f", {args.quantize}" if args.quantize else ""
    print(f"psmnet-export: wrote {', '.join(res['files'])} (opset {args.opset}{kind})")
    if res["max_abs_diff"]:
        print("psmnet-export: ONNX Runtime vs PyTorch on a synthetic pair, max |diff|: "
              + ", ".join(f"{k} {v:.2e}" for k, v in res["max_abs_diff"].items() if not k.endswith("_agreement")))
        agree = {k: v for k, v in res["max_abs_diff"].items() if k.endswith("_agreement")}
        if agree:
            print("psmnet-export: floor pixels on the same side as PyTorch's: "
                  + ", ".join(f"{k[:-len('_agreement')]} {v:.4f}" for k, v in agree.items()))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
