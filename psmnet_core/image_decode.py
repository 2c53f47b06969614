"""One decoder for compressed panoramas (JPEG, PNG, BMP), used by every tool and by the node.

The size is read from the file's header and checked against a pixel limit *before* anything is
decoded, so a small file that would decode to gigabytes (a decompression bomb) costs nothing.
A file that the decoder reports as damaged is refused, not guessed: libjpeg fills a truncated
or corrupt scan with grey and only prints a warning on stderr, so the warnings are captured
around the decode and turned into an error.
"""
from __future__ import annotations

import os
import struct
import tempfile
import threading
from pathlib import Path
from typing import Tuple, Union

import cv2
import numpy as np

# 8192 x 4096 (33.5 MP, 100 MB as RGB): larger than any 360 camera's equirectangular output we know of
DEFAULT_MAX_PIXELS = 8192 * 4096

# what libjpeg and libpng print when they decode past damage instead of failing
# (libpng's "warning"s, such as a known-incorrect sRGB profile, are harmless and not in this list)
_DAMAGE_WORDS = (b"corrupt jpeg data", b"premature end", b"libpng error", b"crc error")

_decode_lock = threading.Lock()  # stderr (fd 2) is process-wide: one captured decode at a time


class ImageDecodeError(ValueError):
    """A compressed image that is refused; ``kind`` is a short counter key for diagnostics."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def image_header(data: Union[bytes, memoryview]) -> Tuple[str, int, int]:
    """(format, width, height) from a JPEG, PNG or BMP header, without decoding the pixels."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ImageDecodeError("corrupt_compressed", "PNG header is truncated (no IHDR chunk)")
        w, h = struct.unpack(">II", data[16:24])
        return "png", int(w), int(h)
    if data[:2] == b"\xff\xd8":
        return ("jpeg",) + _jpeg_size(data)
    if data[:2] == b"BM":
        if len(data) < 26:
            raise ImageDecodeError("corrupt_compressed", "BMP header is truncated")
        w, h = struct.unpack("<ii", data[18:26])
        return "bmp", abs(int(w)), abs(int(h))
    raise ImageDecodeError(
        "unsupported_format",
        f"not a JPEG, PNG or BMP image (first bytes {data[:8].hex() or 'none'})",
    )


def _jpeg_size(data: bytes) -> Tuple[int, int]:
    """Width and height from the first start-of-frame segment of a JPEG."""
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise ImageDecodeError("corrupt_compressed", f"JPEG marker expected at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01,) or 0xD0 <= marker <= 0xD7:  # standalone markers carry no length
            i += 2
            continue
        length = struct.unpack(">H", data[i + 2:i + 4])[0]
        # SOF0..SOF15 except DHT (C4), JPG (C8) and DAC (CC)
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                break
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return int(w), int(h)
        if marker in (0xD9, 0xDA):  # end of image or start of scan before any frame header
            break
        i += 2 + length
    raise ImageDecodeError("corrupt_compressed", "JPEG has no readable frame header (SOF)")


def check_image_size(width: int, height: int, max_pixels: int = DEFAULT_MAX_PIXELS, what: str = "image") -> None:
    """Refuse an empty image or one of more than ``max_pixels`` pixels (kind ``too_large``)."""
    if width <= 0 or height <= 0:
        raise ImageDecodeError("empty_image", f"{what} has size {width}x{height}")
    if width * height > max_pixels:
        raise ImageDecodeError(
            "too_large",
            f"{what} is {width}x{height} = {width * height} pixels, above the limit of {max_pixels} "
            "(raise the maximum image pixels option if this camera really is that large)",
        )


def _decode_capturing_warnings(buf: np.ndarray) -> Tuple[Union[np.ndarray, None], bytes]:
    """cv2.imdecode with whatever the codec libraries print on stderr during the call."""
    with _decode_lock, tempfile.TemporaryFile() as cap:
        saved = os.dup(2)
        try:
            os.dup2(cap.fileno(), 2)
            # the header's size is the stored one: EXIF rotation would swap it (and panoramas are never rotated)
            bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        cap.seek(0)
        printed = cap.read(65536)
    return bgr, printed


def decode_image(data: Union[bytes, bytearray, memoryview, np.ndarray], max_pixels: int = DEFAULT_MAX_PIXELS,
                 what: str = "image") -> np.ndarray:
    """Compressed bytes -> (H, W, 3) uint8 RGB; ImageDecodeError (with ``kind``) for anything doubtful."""
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1).view(np.uint8)
    if buf.size == 0:
        raise ImageDecodeError("corrupt_compressed", f"{what} has no data")
    try:
        # the whole buffer: metadata segments (EXIF, XMP, ICC) can put a JPEG's frame header past 64 KiB
        fmt, w, h = image_header(memoryview(buf))  # no copy: only segment headers are read
    except ImageDecodeError as exc:
        raise ImageDecodeError(exc.kind, f"{what} ({buf.size} bytes) could not be decoded: {exc}") from None
    check_image_size(w, h, max_pixels, what)
    bgr, printed = _decode_capturing_warnings(buf)
    if bgr is None:
        raise ImageDecodeError("corrupt_compressed", f"{what} ({fmt}, {buf.size} bytes) could not be decoded")
    damage = [line for line in printed.splitlines() if any(word in line.lower() for word in _DAMAGE_WORDS)]
    other = b"".join(line + b"\n" for line in printed.splitlines() if line not in damage)
    if other:  # what another thread printed meanwhile: pass it on
        os.write(2, other)
    if damage:
        reason = damage[0].decode("utf-8", "replace").strip()
        raise ImageDecodeError("damaged", f"{what} ({fmt}, {buf.size} bytes) is damaged: {reason}")
    if bgr.shape[:2] != (h, w):
        raise ImageDecodeError(
            "corrupt_compressed", f"{what} decoded to {bgr.shape[1]}x{bgr.shape[0]}, its header says {w}x{h}"
        )
    return np.ascontiguousarray(bgr[:, :, ::-1])


def read_image_file(path: Union[str, os.PathLike], max_pixels: int = DEFAULT_MAX_PIXELS, what: str = "image") -> np.ndarray:
    """An image file -> RGB, with the same checks as :func:`decode_image`; errors name the file."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise ImageDecodeError("not_found", f"{what} not found: {p}") from None
    except (IsADirectoryError, PermissionError, OSError) as exc:
        raise ImageDecodeError("unreadable", f"{what} cannot be read: {p}: {exc.strerror or exc}") from None
    try:
        return decode_image(data, max_pixels, what)
    except ImageDecodeError as exc:
        raise ImageDecodeError(exc.kind, f"{exc} [{p}]") from None
