"""``psmnet-infer``: batch inference over a JSON Lines file of pairs (CONVENTIONS section 7).

    psmnet-infer PAIRS.jsonl --out OUT.jsonl [--resume] [--checkpoint PATH] [--device D]

Each input line is one pair; image paths are relative to the JSONL file's folder
unless absolute. Each output line, in the same order, is the estimate or
``{"id": ..., "error": "..."}`` for a line that cannot be processed; the run goes
on past bad lines. Lines are written as they are answered, so an interrupted run
(Ctrl-C, SIGTERM, a crash) leaves valid JSON Lines in input order, and ``--resume``
continues it where it stopped.
"""
from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path
from typing import IO, Any, Dict, List, Optional, Sequence, Tuple

from tqdm import tqdm

from .cli_io import (OutputPathError, check_writable_file, decode_line, dumps_strict, finite_number, int_in,
                     loads_line, refuse_inputs, short_repr, split_jsonl)
from .image_decode import DEFAULT_MAX_PIXELS, ImageDecodeError, read_image_file
from .estimator_options import add_cli_arguments, from_cli

REQUIRED = ("id", "anchor_image", "secondary_image", "pose_guess", "camera_height")


class LineError(ValueError):
    """A pair line that cannot be processed; the message is the reason written to the output."""


def _number(value: Any, name: str) -> float:
    """A JSON number as a finite float; LineError otherwise (a 400-digit integer included)."""
    try:
        return finite_number(value, name)
    except ValueError as exc:
        raise LineError(str(exc)) from None


def parse_line(text: str, base: Path) -> Tuple[Any, Dict[str, Any]]:
    """(id, fields) of one JSONL line, image paths resolved against ``base``; LineError when malformed."""
    try:
        rec = loads_line(text)
    except ValueError as exc:
        raise LineError(str(exc)) from None
    if not isinstance(rec, dict):
        raise LineError(f"expected a JSON object, got {type(rec).__name__}")
    pid = rec.get("id")
    missing = [k for k in REQUIRED if k not in rec]
    if missing:
        raise LineError(f"missing field(s): {', '.join(missing)}")
    try:  # the id comes back on the output line, which is strict JSON
        dumps_strict(pid)
    except (ValueError, RecursionError):
        raise LineError("id must be strict JSON (no NaN or Infinity): it could not be written back") from None
    pg = rec["pose_guess"]
    if not isinstance(pg, dict) or any(k not in pg for k in ("x", "y", "yaw")):
        raise LineError('pose_guess must be an object {"x": m, "y": m, "yaw": rad}')
    vals = [_number(pg[k], f"pose_guess.{k}") for k in ("x", "y", "yaw")]
    h = _number(rec["camera_height"], "camera_height")
    if h <= 0:
        raise LineError(f"camera_height must be a finite positive number of metres, got {h!r}")
    paths = {}
    for k in ("anchor_image", "secondary_image"):
        if not isinstance(rec[k], str) or not rec[k]:
            raise LineError(f"{k} must be a non-empty path string")
        p = Path(rec[k])
        paths[k] = p if p.is_absolute() else base / p
    return pid, {"paths": paths, "pose": vals, "camera_height": h}


def line_id(raw: bytes) -> Any:
    """The ``id`` of an input line as its output line will carry it (None when the line has none, or an id
    that strict JSON cannot hold, such as NaN)."""
    try:
        rec = loads_line(decode_line(raw))
    except ValueError:
        return None
    pid = rec.get("id") if isinstance(rec, dict) else None
    try:
        dumps_strict(pid)
    except (ValueError, RecursionError):
        return None
    return pid


def error_line(pid: Any, reason: str) -> str:
    try:
        return dumps_strict({"id": pid, "error": reason})
    except (ValueError, RecursionError):  # an id that strict JSON cannot hold
        return dumps_strict({"id": None, "error": f"{reason} (the line's id could not be written back)"})


def result_line(pid: Any, res: Any) -> Tuple[str, bool]:
    """(output line, whether it is an error line) for an estimate."""
    try:
        return dumps_strict(res.to_json(pid)), False
    except (ValueError, RecursionError):
        return error_line(pid, "the estimate holds a non-finite number (NaN or infinity) and was not written"), True


class OrderedOutput:
    """Writes answered lines to the output file in input order, each flushed as soon as every line before it
    is answered, so the file is valid JSON Lines at every moment."""

    def __init__(self, f: IO[bytes], start: int) -> None:
        self.f = f
        self.next = start
        self.waiting: Dict[int, str] = {}
        self.failed = 0
        self.answered = 0

    def put(self, idx: int, line: str, failed: bool) -> None:
        self.waiting[idx] = line
        self.failed += failed
        self.answered += 1
        while self.next in self.waiting:
            self.f.write(self.waiting.pop(self.next).encode("ascii") + b"\n")
            self.next += 1
        self.f.flush()


def resume_point(out: Path, lines: Sequence[bytes]) -> int:
    """How many input lines ``out`` already answers. Every complete line is checked first; only then is a
    last line cut by a hard kill removed (and only when it is the start of a result line). An output that
    does not answer this input line by line is refused (OutputPathError) and left as it is."""
    data = out.read_bytes()
    cut = data.rfind(b"\n") + 1
    tail = data[cut:]
    done = split_jsonl(data[:cut])
    if len(done) > len(lines):
        raise OutputPathError(f"--out {out} has {len(done)} lines but the input has {len(lines)}; it answers another "
                              "input and cannot be resumed")
    for k, raw in enumerate(done):
        try:
            rec = loads_line(decode_line(raw))
        except ValueError as exc:
            raise OutputPathError(f"--out {out} line {k + 1} is not a result line ({exc}); cannot resume") from None
        if not isinstance(rec, dict) or "id" not in rec or rec["id"] != line_id(lines[k]):
            got = rec.get("id") if isinstance(rec, dict) else rec
            raise OutputPathError(f"--out {out} line {k + 1} has id {short_repr(got)} but input line {k + 1} has id "
                                  f"{short_repr(line_id(lines[k]))}; it answers another input and cannot be resumed")
    if tail:
        if not tail.startswith(b'{"id": ') or len(done) >= len(lines):
            raise OutputPathError(f"--out {out} ends in {len(tail)} bytes that are not the start of a result line; "
                                  "cannot resume")
        with open(out, "r+b") as f:  # the line a hard kill cut short: answered again below
            f.truncate(cut)
    return len(done)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="psmnet-infer", description=__doc__.split("\n\n")[0])
    ap.add_argument("pairs", type=Path, help="input JSON Lines file, one pair per line")
    ap.add_argument("--out", type=Path, required=True,
                    help="output JSON Lines file, written as pairs are answered; must not exist unless --resume")
    ap.add_argument("--resume", action="store_true",
                    help="continue an interrupted run: keep the lines --out already has and answer the rest")
    ap.add_argument("--checkpoint", type=Path, default=None, help="PSMNet checkpoint (default: the shipped one)")
    ap.add_argument("--batch-size", type=int_in(1, 1024), default=1, help="pairs per network run (default 1)")
    ap.add_argument("--num-threads", type=int_in(1, 1024), default=None,
                    help="CPU threads of torch and ONNX Runtime (default: their choice)")
    add_cli_arguments(ap)  # the estimator's options, as every entry point offers them
    ap.add_argument("--max-image-pixels", type=int_in(1), default=DEFAULT_MAX_PIXELS,
                    help=f"refuse images with more pixels, read from the file header before decoding "
                         f"(default {DEFAULT_MAX_PIXELS})")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


class _Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C: stop after the line being written, keep the output valid."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise _Terminated()


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    from .checkpoint import CheckpointError
    from .inference import PSMNetEstimator

    def fatal(msg: str) -> int:
        print(f"psmnet-infer: error: {msg}", file=sys.stderr)
        return 2

    if not args.pairs.is_file():
        return fatal(f"input file not found: {args.pairs}")
    # every check on the output before the model loads and before any work
    try:
        refuse_inputs([("--out", args.out)], [args.pairs] + [p for p in (args.checkpoint, args.onnx_dir) if p])
        check_writable_file("--out", args.out)
        if args.out.exists() and not args.resume:
            raise OutputPathError(f"--out {args.out} already exists; pass --resume to continue that run, "
                                  "or choose a new path (results are never overwritten)")
        lines = split_jsonl(args.pairs.read_bytes())
        done = 0
        if args.resume and args.out.exists():
            with open(args.out, "ab"):  # an existing output must be appendable, found before the model loads
                pass
            done = resume_point(args.out, lines)
    except (OutputPathError, OSError) as exc:
        return fatal(str(exc))
    try:
        est = PSMNetEstimator.from_options(args.checkpoint, from_cli(args), num_threads=args.num_threads)
    except (CheckpointError, FileNotFoundError, ValueError, RuntimeError) as exc:  # RuntimeError: ONNX files
        return fatal(str(exc))

    base = args.pairs.resolve().parent
    args.out.parent.mkdir(parents=True, exist_ok=True)
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        with open(args.out, "ab") as f:
            out = OrderedOutput(f, done)
            try:
                _answer(lines, done, base, est, out, args)
            except KeyboardInterrupt:
                print(f"\npsmnet-infer: interrupted; {out.next} of {len(lines)} line(s) are in {args.out} "
                      "(valid JSON Lines); run the same command with --resume to finish", file=sys.stderr)
                return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    n = len(lines) - done
    print(f"psmnet-infer: {out.answered - out.failed} pair(s) estimated, {out.failed} error(s)"
          + (f", {done} line(s) kept from the earlier run" if done else "") + f"; wrote {args.out}", file=sys.stderr)
    if n > 0 and out.failed == n:
        print("psmnet-infer: error: every pair failed (see the error lines)", file=sys.stderr)
        return 1
    return 0


def _answer(lines: Sequence[bytes], start: int, base: Path, est: Any, out: OrderedOutput,
            args: argparse.Namespace) -> None:
    """Answer input lines ``start..`` into ``out``: parse and decode each, run the network in batches."""
    pending: List[Tuple[int, Any, Any, float]] = []  # (line index, id, prepared pair, decode ms)

    def run(batch: List[Tuple[int, Any, Any, float]]) -> None:
        try:
            results = est.run_prepared([p for _, _, p, _ in batch])
        except Exception as exc:  # noqa: BLE001 - one bad pair must not fail the others of its batch
            if len(batch) > 1:
                for item in batch:
                    run([item])
                return
            idx, pid, _, _ = batch[0]
            out.put(idx, error_line(pid, f"inference failed: {type(exc).__name__}: {exc}"), True)
            return
        for (idx, pid, _, dec_ms), res in zip(batch, results):
            res.timing_ms = {"decode_ms": dec_ms, **res.timing_ms, "total_ms": res.timing_ms["total_ms"] + dec_ms}
            out.put(idx, *result_line(pid, res))

    bar = tqdm(range(start, len(lines)), desc="psmnet-infer", unit="pair", disable=args.no_progress,
               initial=start, total=len(lines))
    for idx in bar:
        raw = lines[idx]
        pid = line_id(raw)
        try:
            text = decode_line(raw)
            if not text.strip():
                raise LineError("empty line")
            pid, rec = parse_line(text, base)
            t0 = time.perf_counter()
            a = read_image_file(rec["paths"]["anchor_image"], args.max_image_pixels, "anchor_image")
            b = read_image_file(rec["paths"]["secondary_image"], args.max_image_pixels, "secondary_image")
            dec_ms = (time.perf_counter() - t0) * 1e3
            prepared = est.prepare(a, b, rec["pose"], rec["camera_height"])
        except (LineError, ImageDecodeError, ValueError) as exc:
            out.put(idx, error_line(pid, str(exc)), True)
            continue
        pending.append((idx, pid, prepared, dec_ms))
        if len(pending) >= args.batch_size:
            run(pending[:])
            pending.clear()
    if pending:
        run(pending[:])
    bar.close()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
