"""``psmnet-replay``: run the estimator over a recorded bag, as the node would, without ROS running.

Reads sqlite3 (.db3) and mcap bags with rosbags, pairs the messages with the node's synchroniser,
converts and checks them with the node's functions, runs the estimator, and writes an output bag
(the input topics passed through, plus refined pose, layout and marker), a JSONL of the results
(CONVENTIONS 7 output lines) and, optionally, one picture per pair.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence

import numpy as np
from tqdm import tqdm

from psmnet_core.estimate import PairEstimate
from psmnet_core.atomic_io import atomic_write_text, current_umask
from psmnet_core.cli_io import (OutputPathError, check_writable_dir, check_writable_file, dumps_strict, float_in,
                                int_in, refuse_inputs)
from psmnet_core.estimator_options import add_cli_arguments, from_cli
from psmnet_ros.msg_types import typestore_types
from psmnet_ros.pair_processing import BadInput, MarkerStyle, PairInput, build_outputs, prepare_pair
from psmnet_ros.sync import ApproximateTimeSynchronizer, stamp_to_ns, valid_stamp_ns

GROUND_TRUTH_FILE = "ground_truth.json"  # optional sidecar in the bag folder (see msg_examples/)
DEFAULT_TOPICS = {
    "anchor": ("/anchor/image/compressed", "/anchor/image"),
    "secondary": ("/secondary/image/compressed", "/secondary/image"),
    "pose": ("/pose_guess",),
}
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POSE_TYPE = "geometry_msgs/msg/PoseStamped"


class ReplayError(RuntimeError):
    """A bag that cannot be replayed (missing topics, empty bag, existing output ...)."""


@dataclass
class ReplayOptions:
    anchor_topic: Optional[str] = None  # None: the first of DEFAULT_TOPICS present in the bag
    secondary_topic: Optional[str] = None
    pose_topic: Optional[str] = None
    output_namespace: str = "/psmnet"
    camera_height: Optional[float] = None  # None: from the ground-truth sidecar, else 1.6 m
    ceiling_height: Optional[float] = None  # only for drawing pictures
    slop: float = 0.05
    queue_size: int = 10
    max_tilt_deg: float = 5.0
    marker: Optional[MarkerStyle] = field(default_factory=MarkerStyle)
    storage: str = "mcap"
    jsonl: Optional[Path] = None
    pictures: Optional[Path] = None
    ground_truth: Optional[Path] = None  # None: <bag>/ground_truth.json when present
    progress: bool = True


@dataclass
class ReplayedPair:
    """One synchronised triple of the bag and what became of it."""

    index: int
    pair_id: str
    stamp_ns: int
    frame_id: str
    guess: Optional[np.ndarray]
    estimate: Optional[PairEstimate] = None
    error: Optional[str] = None
    error_kind: Optional[str] = None
    picture: Optional[Path] = None


@dataclass
class ReplayResult:
    pairs: List[ReplayedPair]
    output_bag: Path
    topics: Dict[str, str]
    camera_height: float
    ground_truth: Optional[Dict[str, Any]]
    messages_read: int = 0
    skipped_messages: Dict[str, int] = field(default_factory=dict)  # kind -> count, messages never paired
    read_error: Optional[str] = None  # the bag could not be read past some point; what came before was replayed


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def load_ground_truth(path: Path) -> Dict[str, Any]:
    """The sidecar written by msg_examples/make_example_bag.py: ``pairs`` keyed by stamp."""
    with open(path) as f:
        data = json.load(f)
    if "pairs" not in data:
        raise ReplayError(f"{path}: ground-truth file has no 'pairs' list")
    return data


def _describe_topics(topics: Dict[str, Any]) -> str:
    if not topics:
        return "the bag has no topics"
    return "the bag has: " + ", ".join(f"{t} [{info.msgtype}, {info.msgcount} msgs]" for t, info in sorted(topics.items()))


def _pick_topic(role: str, given: Optional[str], topics: Dict[str, Any], wanted_types: Sequence[str]) -> str:
    names = [given] if given else list(DEFAULT_TOPICS[role])
    for name in names:
        if name in topics:
            msgtype = topics[name].msgtype
            if msgtype not in wanted_types:
                raise ReplayError(f"{role} topic {name} has type {msgtype}, expected {' or '.join(wanted_types)}")
            if topics[name].msgcount == 0:
                raise ReplayError(f"{role} topic {name} has no messages; {_describe_topics(topics)}")
            return name
    option = {"anchor": "--anchor-topic", "secondary": "--secondary-topic", "pose": "--pose-topic"}[role]
    raise ReplayError(f"{role} topic {' or '.join(names)} not found (choose one with {option}); "
                      f"{_describe_topics(topics)}")


def _write_jsonl_atomic(path: Path, lines: List[Dict[str, Any]]) -> None:
    atomic_write_text(path, "".join(_strict_line(line) + "\n" for line in lines))


def _strict_line(line: Dict[str, Any]) -> str:
    try:
        return dumps_strict(line)
    except ValueError:  # a non-finite number in an estimate: the pair becomes an error line
        keep = {k: line[k] for k in ("id", "stamp_ns", "frame_id") if k in line}
        return dumps_strict({**keep, "error": "the estimate holds a non-finite number (NaN or infinity)",
                             "error_kind": "estimator"})


STAGING_MARKER = ".psmnet-replay-staging"  # in each staging folder: the PID of the replay writing it


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def remove_stale_staging(output_bag: Path) -> List[Path]:
    """Remove the hidden partial bags that killed runs (SIGKILL, power loss) left beside ``output_bag``:
    only folders replay made (they hold its marker) whose process is gone."""
    removed = []
    parent = output_bag.parent
    if not parent.is_dir():
        return removed
    prefix = f".{output_bag.name}."
    for name in os.listdir(parent):  # no glob: the bag's name may hold glob characters
        cand = parent / name
        marker = cand / STAGING_MARKER
        if not name.startswith(prefix) or not cand.is_dir() or not marker.is_file():
            continue
        try:
            pid = int(marker.read_text().strip())
        except (OSError, ValueError):
            continue
        if not _pid_alive(pid) and {c.name for c in cand.iterdir()} <= {STAGING_MARKER, output_bag.name}:
            shutil.rmtree(cand, ignore_errors=True)
            removed.append(cand)
    return removed


def record_to_json(rec: ReplayedPair) -> Dict[str, Any]:
    """A CONVENTIONS 7 output line, plus the stamp, frame and guess of the pair."""
    if rec.estimate is None:
        out: Dict[str, Any] = {"id": rec.pair_id, "error": rec.error or "unknown error"}
        if rec.error_kind:
            out["error_kind"] = rec.error_kind
    else:
        out = rec.estimate.to_json(rec.pair_id)
    out["stamp_ns"] = int(rec.stamp_ns)
    out["frame_id"] = rec.frame_id
    if rec.guess is not None:
        out["pose_guess"] = {"x": float(rec.guess[0]), "y": float(rec.guess[1]), "yaw": float(rec.guess[2])}
    return out


def check_bag(input_bag: Path, options: ReplayOptions = ReplayOptions()) -> Dict[str, str]:
    """The (anchor, secondary, pose) topics replay would use; :class:`ReplayError` when the bag does not fit."""
    from rosbags.highlevel import AnyReader

    if not Path(input_bag).exists():
        raise ReplayError(f"input bag {input_bag} does not exist")
    try:
        with AnyReader([Path(input_bag)], default_typestore=_typestore()) as reader:
            return _choose_topics(Path(input_bag), reader, options)
    except ReplayError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags raises several kinds for unreadable bags
        raise ReplayError(f"cannot read bag {input_bag}: {exc}") from exc


def _choose_topics(input_bag: Path, reader: Any, options: ReplayOptions) -> Dict[str, str]:
    topics = reader.topics
    if not topics or reader.message_count == 0:
        raise ReplayError(f"bag {input_bag} is empty; {_describe_topics(topics)}")
    return {
        "anchor": _pick_topic("anchor", options.anchor_topic, topics, IMAGE_TYPES),
        "secondary": _pick_topic("secondary", options.secondary_topic, topics, IMAGE_TYPES),
        "pose": _pick_topic("pose", options.pose_topic, topics, (POSE_TYPE,)),
    }


def _replay_settings(input_bag: Path, options: ReplayOptions) -> tuple:
    """(ground truth or None, camera height, ceiling height, truth by stamp): the options, else the sidecar."""
    gt_path = options.ground_truth or (input_bag / GROUND_TRUTH_FILE if input_bag.is_dir() else None)
    ground_truth = load_ground_truth(gt_path) if gt_path is not None and Path(gt_path).is_file() else None
    camera_height = options.camera_height
    if camera_height is None:
        camera_height = float(ground_truth.get("camera_height", 1.6)) if ground_truth else 1.6
    ceiling_height = options.ceiling_height
    if ceiling_height is None:
        ceiling_height = float(ground_truth.get("ceiling_height", 2.7)) if ground_truth else 2.7
    gt_by_stamp = {int(p["stamp_ns"]): p for p in ground_truth["pairs"]} if ground_truth else {}
    return ground_truth, camera_height, ceiling_height, gt_by_stamp


@contextlib.contextmanager
def _open_reader(input_bag: Path, ts: Any) -> Iterator[Any]:
    """rosbags' AnyReader, its many ways of failing to open a bag turned into ReplayError."""
    from rosbags.highlevel import AnyReader

    try:
        reader_cm = AnyReader([input_bag], default_typestore=ts)
        reader = reader_cm.__enter__()
    except Exception as exc:  # noqa: BLE001 - rosbags raises several kinds for unreadable bags
        raise ReplayError(f"cannot read bag {input_bag}: {exc}") from exc
    try:
        yield reader
    finally:
        reader_cm.__exit__(None, None, None)


@contextlib.contextmanager
def _staged_output(output_bag: Path) -> Iterator[Path]:
    """The path to write the bag at: inside a marked folder beside ``output_bag``, moved into place only when the
    block ends normally; the folder is removed in every case (an interrupted run leaves nothing)."""
    for stale in remove_stale_staging(output_bag):
        print(f"psmnet-replay: removed the partial output {stale} of an earlier run that was killed", file=sys.stderr)
    output_bag.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=output_bag.parent, prefix=f".{output_bag.name}."))
    try:
        (staging / STAGING_MARKER).write_text(str(os.getpid()))
        partial = staging / output_bag.name
        yield partial
        # the writer made the bag folder inside a 0700 temporary folder: give it what mkdir would
        os.chmod(partial, 0o777 & ~current_umask())
        os.replace(partial, output_bag)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _output_connections(writer: Any, reader: Any, ts: Any, options: ReplayOptions) -> tuple:
    """(input topic -> connection, result kind -> connection) of the output bag."""
    out_conns: Dict[str, Any] = {}
    for conn in reader.connections:
        if conn.topic in out_conns:
            continue
        if conn.msgtype in ts.types:
            out_conns[conn.topic] = writer.add_connection(conn.topic, conn.msgtype, typestore=ts)
        else:  # a type the typestore lacks: keep the bag's own definition
            out_conns[conn.topic] = writer.add_connection(conn.topic, conn.msgtype, msgdef=conn.msgdef.data,
                                                          rihs01=conn.digest)
    ns = options.output_namespace.rstrip("/")
    result_conns = {
        "refined_pose": writer.add_connection(f"{ns}/refined_pose", "geometry_msgs/msg/PoseWithCovarianceStamped",
                                              typestore=ts),
        "layout": writer.add_connection(f"{ns}/layout", "geometry_msgs/msg/PolygonStamped", typestore=ts),
    }
    if options.marker is not None:
        result_conns["layout_marker"] = writer.add_connection(f"{ns}/layout_marker", "visualization_msgs/msg/Marker",
                                                              typestore=ts)
    return out_conns, result_conns


class _Messages:
    """The bag's messages (of ``connections``, default all); a reader error (a damaged chunk) ends them and is
    kept in ``error``. Shared by the replay, ``iter_bag_pairs`` and the floor-plan bag reader."""

    def __init__(self, reader: Any, connections: Optional[List[Any]] = None) -> None:
        self.reader = reader
        self.connections = connections
        self.count = 0
        self.error: Optional[str] = None

    def __iter__(self) -> Iterator[tuple]:
        messages = iter(self.reader.messages() if self.connections is None
                        else self.reader.messages(connections=self.connections))
        while True:
            try:
                item = next(messages)
            except StopIteration:
                return
            except Exception as exc:  # noqa: BLE001 - a damaged chunk ends the reading, not the run
                self.error = f"the bag cannot be read past message {self.count} ({type(exc).__name__}: {exc})"
                return
            self.count += 1
            yield item


def _decode(reader: Any, conn: Any, raw: bytes, n: int, skipped: Dict[str, int]) -> Optional[tuple]:
    """(message, stamp ns) of an input message, or None with the message counted under its kind."""
    try:
        msg = reader.deserialize(raw, conn.msgtype)
    except Exception as exc:  # noqa: BLE001 - one bad message costs that message
        skipped["undecodable"] = skipped.get("undecodable", 0) + 1
        tqdm.write(f"message {n} on {conn.topic} skipped (undecodable, not copied): {type(exc).__name__}: {exc}",
                   file=sys.stderr)
        return None
    try:
        return msg, valid_stamp_ns(msg.header.stamp)
    except ValueError as exc:
        skipped["bad_stamp"] = skipped.get("bad_stamp", 0) + 1
        tqdm.write(f"message {n} on {conn.topic} skipped (bad_stamp): {exc}", file=sys.stderr)
        return msg, None


@dataclass
class PairFromBag:
    """One synchronised triple of a bag as plain arrays: RGB uint8 panoramas, B's guessed pose in A (metres,
    radians, CONVENTIONS 3) and the camera height the replay would use."""

    pair_id: str
    stamp_ns: int
    anchor_rgb: np.ndarray
    secondary_rgb: np.ndarray
    guess: np.ndarray
    camera_height: float


def iter_bag_pairs(input_bag: Path, options: ReplayOptions = ReplayOptions(),
                   skipped: Optional[Dict[str, int]] = None) -> Iterator[PairFromBag]:
    """The bag's pairs as the replay pairs them (same topics, synchroniser and checks), without estimating.

    A message or triple that fails its checks is skipped with a line on stderr and counted in ``skipped``
    (kind -> count) when given; a reader error ends the pairs (the ones before it are yielded)."""
    input_bag = Path(input_bag)
    if not input_bag.exists():
        raise ReplayError(f"input bag {input_bag} does not exist")
    _, camera_height, _, _ = _replay_settings(input_bag, options)
    counts = skipped if skipped is not None else {}
    matched: List[tuple] = []
    sync = ApproximateTimeSynchronizer(3, lambda *m: matched.append(m), queue_size=options.queue_size,
                                       slop=options.slop)
    index = 0
    with _open_reader(input_bag, _typestore()) as reader:
        chosen = _choose_topics(input_bag, reader, options)
        index_of = {chosen["anchor"]: 0, chosen["secondary"]: 1, chosen["pose"]: 2}
        messages = _Messages(reader)
        for conn, timestamp, raw in messages:
            role = index_of.get(conn.topic)
            decoded = None if role is None else _decode(reader, conn, raw, messages.count, counts)
            if decoded is None or decoded[1] is None:
                continue
            sync.note_time(timestamp)
            sync.add(role, decoded[1], decoded[0])
            while matched:
                triple = matched.pop(0)
                stamp = stamp_to_ns(triple[0].header.stamp)
                pair_id = f"pair_{index:04d}_{stamp}"
                index += 1
                try:
                    pair: PairInput = prepare_pair(*triple, max_tilt_deg=options.max_tilt_deg)
                except BadInput as exc:
                    counts[exc.kind] = counts.get(exc.kind, 0) + 1
                    tqdm.write(f"pair {pair_id} skipped: {exc}", file=sys.stderr)
                    continue
                yield PairFromBag(pair_id, stamp, pair.anchor_rgb, pair.secondary_rgb, np.asarray(pair.guess, float),
                              camera_height)
    if messages.error:
        counts["read_error"] = counts.get("read_error", 0) + 1
        tqdm.write(f"{input_bag}: {messages.error}; the pairs before it were read", file=sys.stderr)


def replay_bag(input_bag: Path, output_bag: Path, estimator: Any, options: ReplayOptions = ReplayOptions()
               ) -> ReplayResult:
    """Replay ``input_bag`` through ``estimator`` (anything with the PSMNetEstimator ``estimate`` method)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    input_bag, output_bag = Path(input_bag), Path(output_bag)
    if not input_bag.exists():
        raise ReplayError(f"input bag {input_bag} does not exist")
    if output_bag.exists():
        raise ReplayError(f"output bag {output_bag} already exists; choose a new path (bags are never overwritten)")
    storage = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}.get(options.storage)
    if storage is None:
        raise ReplayError(f"unknown storage {options.storage!r} (mcap or sqlite3)")
    ground_truth, camera_height, ceiling_height, gt_by_stamp = _replay_settings(input_bag, options)

    ts = _typestore()
    types = typestore_types(ts)
    records: List[ReplayedPair] = []
    matched: List[tuple] = []
    sync = ApproximateTimeSynchronizer(3, lambda *m: matched.append(m), queue_size=options.queue_size,
                                       slop=options.slop)
    if options.pictures is not None:
        Path(options.pictures).mkdir(parents=True, exist_ok=True)
    skipped: Dict[str, int] = {}

    def answer(triple: tuple, timestamp: int, writer: Any, result_conns: Dict[str, Any]) -> None:
        rec = _process(len(records), triple, estimator, types, camera_height, options)
        records.append(rec)
        if rec.estimate is None:
            return
        outs = build_outputs(types, rec.estimate, rec.stamp_ns, rec.frame_id, camera_height, options.marker)
        for key, out_msg in (("refined_pose", outs.refined_pose), ("layout", outs.layout),
                             ("layout_marker", outs.marker)):
            if out_msg is not None:
                writer.write(result_conns[key], timestamp, ts.serialize_cdr(out_msg, out_msg.__msgtype__))
        if options.pictures is not None:
            try:
                rec.picture = _draw_picture(Path(options.pictures), rec, triple[0], triple[1], camera_height,
                                            ceiling_height, gt_by_stamp.get(rec.stamp_ns))
            except Exception as exc:  # noqa: BLE001 - a picture is not worth the run
                tqdm.write(f"pair {rec.pair_id}: no picture: {type(exc).__name__}: {exc}", file=sys.stderr)

    with _open_reader(input_bag, ts) as reader:
        chosen = _choose_topics(input_bag, reader, options)
        index_of = {chosen["anchor"]: 0, chosen["secondary"]: 1, chosen["pose"]: 2}
        messages = _Messages(reader)
        with _staged_output(output_bag) as partial, Writer(partial, version=9, storage_plugin=storage) as writer:
            out_conns, result_conns = _output_connections(writer, reader, ts, options)
            bar = tqdm(total=reader.message_count, desc="replay", unit="msg", disable=not options.progress)
            for conn, timestamp, raw in messages:
                bar.update(1)
                index = index_of.get(conn.topic)
                decoded = None if index is None else _decode(reader, conn, raw, messages.count, skipped)
                if index is not None and decoded is None:
                    continue  # undecodable: not copied either, a reader of the output would fail on it too
                writer.write(out_conns[conn.topic], timestamp, raw)
                if decoded is None or decoded[1] is None:
                    continue
                sync.note_time(timestamp)
                sync.add(index, decoded[1], decoded[0])
                while matched:
                    answer(matched.pop(0), timestamp, writer, result_conns)
                    bar.set_postfix(pairs=len(records))
            bar.close()
    read_error = None
    if messages.error:
        read_error = f"{messages.error}; the pairs before it were replayed"
        tqdm.write(f"psmnet-replay: error: {read_error}", file=sys.stderr)

    if options.jsonl is not None:
        _write_jsonl_atomic(Path(options.jsonl), [record_to_json(r) for r in records])
    return ReplayResult(pairs=records, output_bag=output_bag, topics=chosen, camera_height=camera_height,
                        ground_truth=ground_truth, messages_read=messages.count, skipped_messages=skipped,
                        read_error=read_error)


def _process(index: int, triple: tuple, estimator: Any, types: Any, camera_height: float,
             options: ReplayOptions) -> ReplayedPair:
    anchor_msg, _, pose_msg = triple
    stamp = stamp_to_ns(anchor_msg.header.stamp)
    rec = ReplayedPair(index=index, pair_id=f"pair_{index:04d}_{stamp}", stamp_ns=stamp,
                     frame_id=str(anchor_msg.header.frame_id), guess=None)
    try:
        pair: PairInput = prepare_pair(*triple, max_tilt_deg=options.max_tilt_deg)
    except BadInput as exc:
        rec.error, rec.error_kind = str(exc), exc.kind
        tqdm.write(f"pair {rec.pair_id} skipped: {exc}", file=sys.stderr)
        return rec
    rec.guess = pair.guess
    try:
        rec.estimate = estimator.estimate(pair.anchor_rgb, pair.secondary_rgb, pair.guess, camera_height)
        build_outputs(types, rec.estimate, stamp, rec.frame_id, camera_height, None)  # validates the estimate
    except Exception as exc:  # noqa: BLE001 - one failed pair must not end the replay
        rec.estimate, rec.error, rec.error_kind = None, f"estimator failed: {type(exc).__name__}: {exc}", "estimator"
        tqdm.write(f"pair {rec.pair_id}: {rec.error}", file=sys.stderr)
    return rec


def _draw_picture(folder: Path, rec: ReplayedPair, anchor_msg: Any, secondary_msg: Any, camera_height: float,
                  ceiling_height: float, truth: Optional[Dict[str, Any]]) -> Path:
    """Both panoramas with the layout drawn on them, and a top-down plot, in one PNG."""
    from psmnet_ros.pictures import compose_pair_picture

    path = folder / f"{rec.pair_id}.png"
    compose_pair_picture(path, rec, anchor_msg, secondary_msg, camera_height, ceiling_height, truth)
    return path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="psmnet-replay", description=__doc__.splitlines()[0])
    p.add_argument("input_bag", type=Path, help="input bag folder or file (sqlite3 .db3 or .mcap)")
    p.add_argument("--out", type=Path, required=True, help="output bag folder (must not exist)")
    p.add_argument("--anchor-topic", help="default: /anchor/image/compressed or /anchor/image")
    p.add_argument("--secondary-topic", help="default: /secondary/image/compressed or /secondary/image")
    p.add_argument("--pose-topic", help="default: /pose_guess")
    p.add_argument("--output-namespace", default="/psmnet", help="prefix of the output topics (default /psmnet)")
    p.add_argument("--jsonl", type=Path, help="write one result line per pair here")
    p.add_argument("--pictures", type=Path, help="write one PNG per pair into this folder")
    p.add_argument("--checkpoint", help="model checkpoint (default: the shipped model)")
    p.add_argument("--num-threads", type=int_in(1, 1024), default=None,
                   help="CPU threads of torch and ONNX Runtime (default: their choice)")
    add_cli_arguments(p)  # the estimator's options, as every entry point offers them
    p.add_argument("--camera-height", type=float_in(0.0, 10.0, lo_open=True),
                   help="metres, in (0, 10] (default: from ground_truth.json, else 1.6)")
    p.add_argument("--slop", type=float_in(0.0, 60.0, lo_open=True), default=0.05,
                   help="synchroniser slop in seconds, in (0, 60] (default 0.05)")
    p.add_argument("--queue-size", type=int_in(1, 100000), default=10, help="synchroniser queue size (default 10)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="output bag storage")
    p.add_argument("--no-marker", action="store_true", help="do not write the layout marker topic")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def options_from_args(args: argparse.Namespace) -> ReplayOptions:
    return ReplayOptions(anchor_topic=args.anchor_topic, secondary_topic=args.secondary_topic,
                         pose_topic=args.pose_topic, output_namespace=args.output_namespace,
                         camera_height=args.camera_height, slop=args.slop, queue_size=args.queue_size,
                         marker=None if args.no_marker else MarkerStyle(), storage=args.storage, jsonl=args.jsonl,
                         pictures=args.pictures, progress=not args.no_progress)


def estimator_options(args: argparse.Namespace) -> Dict[str, Any]:
    """Estimator keyword options given on the command line (psmnet_core.estimator_options)."""
    out = from_cli(args).changed_kwargs()
    if getattr(args, "num_threads", None):
        out["num_threads"] = args.num_threads
    return out


class _Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C: the partial output bag is removed on the way out."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise _Terminated()


def check_outputs(args: argparse.Namespace) -> None:
    """Every output checked before the model loads: none is or lies in an input, each can be written."""
    inputs = [args.input_bag] + [p for p in (args.checkpoint, getattr(args, "onnx_dir", None)) if p]
    outputs = [("--out", args.out), ("--jsonl", args.jsonl), ("--pictures", args.pictures)]
    refuse_inputs(outputs, inputs)
    # the output bag folder appears whole at the end: nothing else may be written inside it
    refuse_inputs([("--jsonl", args.jsonl), ("--pictures", args.pictures)], [args.out])
    if args.out.exists():
        raise OutputPathError(f"output bag {args.out} already exists; choose a new path (bags are never overwritten)")
    check_writable_dir("--out", args.out.parent)
    if args.jsonl is not None:
        check_writable_file("--jsonl", args.jsonl)
    if args.pictures is not None:
        check_writable_dir("--pictures", args.pictures)


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    from psmnet_ros.estimator_factory import default_estimator_factory, resolve_device

    try:
        device, warning = resolve_device(args.device)
    except ValueError as exc:
        print(f"psmnet-replay: error: {exc}", file=sys.stderr)
        return 2
    if warning:
        print(f"warning: {warning}", file=sys.stderr)
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        options = options_from_args(args)
        check_outputs(args)
        check_bag(args.input_bag, options)  # before the model loads: a wrong bag fails fast
        try:
            estimator = default_estimator_factory(args.checkpoint, device, estimator_options(args))
        except Exception as exc:  # noqa: BLE001 - a corrupt checkpoint raises many kinds; say which file
            raise ReplayError(f"cannot load the model ({args.checkpoint or 'the shipped default'}): "
                              f"{type(exc).__name__}: {exc}") from exc
        result = replay_bag(args.input_bag, args.out, estimator, options)
    except (ReplayError, OutputPathError, FileNotFoundError, ImportError, ValueError) as exc:
        print(f"psmnet-replay: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\npsmnet-replay: interrupted; no output bag was written (the partial one was removed)",
              file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    ok = sum(r.estimate is not None for r in result.pairs)
    skipped = "".join(f", {n} {kind} message(s) skipped" for kind, n in sorted(result.skipped_messages.items()))
    print(f"{len(result.pairs)} pairs ({ok} estimated, {len(result.pairs) - ok} skipped) from "
          f"{result.messages_read} messages{skipped}; wrote {result.output_bag}"
          + (f" and {args.jsonl}" if args.jsonl else "") + (f"; pictures in {args.pictures}" if args.pictures else ""))
    if result.read_error:
        print(f"psmnet-replay: error: {result.read_error}", file=sys.stderr)
        return 1
    if not result.pairs:
        print("psmnet-replay: error: no synchronised pairs found (check the topics and --slop)", file=sys.stderr)
        return 1
    if ok == 0:
        print("psmnet-replay: error: every pair failed (see the messages above and the JSONL's error lines)",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
