"""What the batch tools share to keep users' data safe: argument ranges checked at parse time,
output paths checked before any work, JSON Lines split on newlines only, and strict JSON out.

Each tool (psmnet-infer, psmnet-replay, psmnet-synth, psmnet-eval) calls these instead of its own copy.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable, List, Optional, Tuple, Union

PathLike = Union[str, os.PathLike]


# -------------------------------------------------------------------------------------------------
# argument ranges


def int_in(lo: Optional[int] = None, hi: Optional[int] = None) -> Callable[[str], int]:
    """An argparse ``type`` for an integer in [lo, hi] (None: unbounded), with the range in the message."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"must be {_range_text(lo, hi)}, got {value}")
        return value

    parse.__name__ = "integer"
    return parse


def float_in(lo: Optional[float] = None, hi: Optional[float] = None, lo_open: bool = False,
             hi_open: bool = False) -> Callable[[str], float]:
    """An argparse ``type`` for a finite number in the range (NaN and infinities are refused)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        bad_lo = lo is not None and (value <= lo if lo_open else value < lo)
        bad_hi = hi is not None and (value >= hi if hi_open else value > hi)
        if bad_lo or bad_hi:
            raise argparse.ArgumentTypeError(f"must be {_range_text(lo, hi, lo_open, hi_open)}, got {value:g}")
        return value

    parse.__name__ = "number"
    return parse


def _range_text(lo: Any, hi: Any, lo_open: bool = False, hi_open: bool = False) -> str:
    def num(v: Any) -> str:
        return str(v) if isinstance(v, int) else f"{v:g}"

    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{num(lo)}, {num(hi)}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {num(lo)}"
    return f"{'<' if hi_open else '<='} {num(hi)}"


# -------------------------------------------------------------------------------------------------
# output paths


class OutputPathError(ValueError):
    """An output path that would overwrite an input or cannot be written."""


def _is_within(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def refuse_inputs(outputs: Iterable[Tuple[str, Optional[PathLike]]], inputs: Iterable[PathLike]) -> None:
    """Refuse an output that is, or lies inside, an input (or an input folder that lies inside an output).

    ``outputs`` are (option name, path) pairs; paths are compared after resolving symbolic links.
    """
    ins = [Path(p).resolve() for p in inputs if p is not None]
    for name, out in outputs:
        if out is None:
            continue
        o = Path(out).resolve()
        for i in ins:
            if _is_within(o, i):
                raise OutputPathError(f"{name} {out} is {'the input' if o == i else 'inside the input'} {i}; "
                                      "inputs are never written: choose another path")
            if i.is_dir() and _is_within(i, o):
                raise OutputPathError(f"{name} {out} contains the input {i}; choose another path")


def check_writable_file(name: str, path: PathLike) -> None:
    """The output file ``path`` can be created (or replaced): its folder exists or can be made, no file stands
    in the way, it is not a folder, and the folder is writable. Checked before any work starts."""
    p = Path(path)
    if p.is_dir():
        raise OutputPathError(f"{name} {p} is a folder; give a file path")
    _check_writable_folder(name, p.parent, p)  # Path("x").parent is "."


def check_writable_dir(name: str, path: PathLike) -> None:
    """The output folder ``path`` exists (or can be made) and is writable."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputPathError(f"{name} {p} is a file; give a folder path")
    _check_writable_folder(name, p, p)


def _check_writable_folder(name: str, folder: Path, target: Path) -> None:
    existing = folder
    while not existing.exists():
        if existing.parent == existing:
            break
        existing = existing.parent
    if not existing.is_dir():
        raise OutputPathError(f"{name} {target}: {existing} is a file, so no folder can be made under it")
    try:
        # a real write test: os.access is wrong for root and for read-only mounts
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as exc:
        raise OutputPathError(f"{name} {target}: cannot write in {existing}: {exc.strerror or exc}") from None


def short_repr(value: Any, limit: int = 60) -> str:
    """repr of a value for an error message, cut to ``limit`` (a 400-digit integer is named, not printed)."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 200:
        return f"an integer of {len(str(abs(value)))} digits"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def finite_number(value: Any, name: str) -> float:
    """A JSON number as a finite float; ValueError naming ``name`` otherwise (booleans, strings, NaN,
    infinities and integers too large for a float, such as one of 400 digits)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a finite number, got {short_repr(value)}")
    try:
        out = float(value)
    except OverflowError:
        raise ValueError(f"{name} must be a finite number, got an integer of {len(str(abs(value)))} digits") from None
    if not math.isfinite(out):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return out


# -------------------------------------------------------------------------------------------------
# JSON Lines


def split_jsonl(data: bytes) -> List[bytes]:
    """The lines of a JSON Lines file, split on b"\\n" only (never on U+2028, U+0085 or U+001C, which
    ``str.splitlines`` would also break at); a final newline does not start an empty line."""
    lines = data.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    return [line[:-1] if line.endswith(b"\r") else line for line in lines]


def decode_line(raw: bytes) -> str:
    """One line as text; ValueError naming the byte when it is not UTF-8."""
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"not valid UTF-8 (byte 0x{raw[exc.start]:02x} at column {exc.start + 1})") from None


def loads_line(text: str) -> Any:
    """json.loads that turns every way a hostile line can fail into ValueError with a reason. NaN and
    Infinity are read (so that the line's id can be echoed with the reason); the fields' checks refuse them."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not valid JSON: {exc}") from None
    except RecursionError:
        raise ValueError("not valid JSON: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise ValueError(f"not valid JSON: {exc}") from None


def dumps_strict(obj: Any) -> str:
    """One line of strict JSON (ASCII, no NaN or Infinity): ValueError when ``obj`` holds a non-finite number."""
    return json.dumps(obj, allow_nan=False, ensure_ascii=True)
