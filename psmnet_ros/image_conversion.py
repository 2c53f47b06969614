"""sensor_msgs/Image and CompressedImage <-> numpy RGB, without cv_bridge.

Works on rclpy messages and on rosbags messages alike (only the field values are read).
Everything that cannot be converted raises :class:`ImageConversionError`, whose ``kind``
names the problem for the node's bad-input counters.
"""
from __future__ import annotations

from typing import Any, Dict, Tuple

import cv2
import numpy as np

from psmnet_core.image_decode import DEFAULT_MAX_PIXELS, ImageDecodeError, check_image_size, decode_image

# encoding -> (numpy dtype, channels, channel order of the result before conversion to RGB)
ENCODINGS: Dict[str, Tuple[np.dtype, int, str]] = {
    "rgb8": (np.dtype(np.uint8), 3, "rgb"),
    "bgr8": (np.dtype(np.uint8), 3, "bgr"),
    "rgba8": (np.dtype(np.uint8), 4, "rgba"),
    "bgra8": (np.dtype(np.uint8), 4, "bgra"),
    "mono8": (np.dtype(np.uint8), 1, "mono"),
    "8UC1": (np.dtype(np.uint8), 1, "mono"),
    "8UC3": (np.dtype(np.uint8), 3, "bgr"),  # OpenCV's default channel order
    "8UC4": (np.dtype(np.uint8), 4, "bgra"),
    "rgb16": (np.dtype(np.uint16), 3, "rgb"),
    "bgr16": (np.dtype(np.uint16), 3, "bgr"),
    "rgba16": (np.dtype(np.uint16), 4, "rgba"),
    "bgra16": (np.dtype(np.uint16), 4, "bgra"),
    "mono16": (np.dtype(np.uint16), 1, "mono"),
    "16UC1": (np.dtype(np.uint16), 1, "mono"),
    "16UC3": (np.dtype(np.uint16), 3, "bgr"),
    "32FC1": (np.dtype(np.float32), 1, "mono"),
}


class ImageConversionError(ValueError):
    """An image message that cannot be turned into an RGB array; ``kind`` is a short counter key."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def _data_bytes(data: Any) -> np.ndarray:
    """The message's data field as a flat uint8 array (bytes, array.array, list or numpy)."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).view(np.uint8).reshape(-1)
    if isinstance(data, (bytes, bytearray, memoryview)):
        return np.frombuffer(data, dtype=np.uint8)
    try:
        return np.frombuffer(memoryview(data), dtype=np.uint8)
    except TypeError:
        return np.asarray(data, dtype=np.uint8).reshape(-1)


def _to_uint8(arr: np.ndarray) -> np.ndarray:
    if arr.dtype == np.uint8:
        return arr
    if arr.dtype == np.uint16:
        return (arr >> 8).astype(np.uint8)
    # float images: values in [0, 1] (NaN and inf count as 0)
    f = np.nan_to_num(arr.astype(np.float32), nan=0.0, posinf=1.0, neginf=0.0)
    return (np.clip(f, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def image_msg_to_rgb(msg: Any, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """``sensor_msgs/Image`` -> (H, W, 3) uint8 RGB, honouring ``step`` padding and ``is_bigendian``.

    Images of more than ``max_pixels`` pixels are refused before anything is allocated."""
    encoding = str(msg.encoding)
    if encoding not in ENCODINGS:
        raise ImageConversionError(
            "unknown_encoding",
            f"unsupported image encoding {encoding!r}; expected one of {', '.join(sorted(ENCODINGS))}",
        )
    dtype, channels, order = ENCODINGS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    try:
        check_image_size(width, height, max_pixels)
    except ImageDecodeError as exc:
        raise ImageConversionError(exc.kind, str(exc)) from None
    pixel_bytes = dtype.itemsize * channels
    if step < width * pixel_bytes:
        raise ImageConversionError(
            "bad_step", f"step {step} is smaller than width {width} x {pixel_bytes} bytes per pixel ({encoding})"
        )
    if step % dtype.itemsize:
        raise ImageConversionError("bad_step", f"step {step} is not a multiple of the {dtype.itemsize}-byte sample")
    raw = _data_bytes(msg.data)
    if raw.size < step * height:
        raise ImageConversionError(
            "short_data", f"data has {raw.size} bytes, expected step {step} x height {height} = {step * height}"
        )
    byteorder = ">" if bool(msg.is_bigendian) else "<"
    typed = raw[: step * height].view(dtype.newbyteorder(byteorder) if dtype.itemsize > 1 else dtype)
    # rows may be padded: view each row as `step` bytes, then crop to the width
    rows = typed.reshape(height, step // dtype.itemsize)
    arr = rows[:, : width * channels].reshape(height, width, channels).astype(dtype, copy=False)
    arr = _to_uint8(np.ascontiguousarray(arr))
    if order == "rgb":
        return arr
    if order == "bgr":
        return np.ascontiguousarray(arr[:, :, ::-1])
    if order == "rgba":
        return np.ascontiguousarray(arr[:, :, :3])
    if order == "bgra":
        return np.ascontiguousarray(arr[:, :, 2::-1])
    return np.repeat(arr, 3, axis=2)


def compressed_msg_to_rgb(msg: Any, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """``sensor_msgs/CompressedImage`` (JPEG, PNG or BMP; ``format`` may be empty) -> (H, W, 3) uint8 RGB.

    The size is checked from the header before decoding; damaged data is refused
    (psmnet_core.image_decode, the decoder every tool shares)."""
    try:
        return decode_image(_data_bytes(msg.data), max_pixels, f"compressed image (format {msg.format!r})")
    except ImageDecodeError as exc:
        raise ImageConversionError(exc.kind, str(exc)) from None


def check_pair_shapes(anchor: np.ndarray, secondary: np.ndarray) -> None:
    """Both panoramas must have the same size and be equirectangular (W = 2H)."""
    if anchor.shape != secondary.shape:
        raise ImageConversionError(
            "size_mismatch",
            f"anchor is {anchor.shape[1]}x{anchor.shape[0]} but secondary is {secondary.shape[1]}x{secondary.shape[0]}",
        )
    h, w = anchor.shape[:2]
    if w != 2 * h:
        raise ImageConversionError("not_2to1", f"panoramas are {w}x{h}; equirectangular input needs width = 2 x height")


def rgb_to_image_fields(rgb: np.ndarray, encoding: str = "rgb8", row_padding: int = 0,
                        bigendian: bool = False) -> Dict[str, Any]:
    """Field values of a ``sensor_msgs/Image`` (less the header) holding ``rgb`` in ``encoding``.

    ``row_padding`` extra bytes per row and ``bigendian`` 16-bit samples make the less common
    (valid) layouts, for tests and example data.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
    if encoding not in ENCODINGS:
        raise ValueError(f"unsupported encoding {encoding!r}")
    dtype, channels, order = ENCODINGS[encoding]
    arr = rgb
    if order == "bgr":
        arr = rgb[:, :, ::-1]
    elif order == "rgba":
        arr = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=2)
    elif order == "bgra":
        arr = np.concatenate([rgb[:, :, ::-1], np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=2)
    elif order == "mono":
        arr = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)[:, :, None]
    if dtype == np.uint16:
        arr = arr.astype(np.uint16) * 257
    elif dtype == np.float32:
        arr = arr.astype(np.float32) / 255.0
    arr = np.ascontiguousarray(arr.astype(dtype.newbyteorder(">" if bigendian else "<")))
    h, w = arr.shape[:2]
    row = arr.reshape(h, -1).view(np.uint8)
    if row_padding:
        row = np.concatenate([row, np.zeros((h, row_padding), np.uint8)], axis=1)
    return {
        "height": h,
        "width": w,
        "encoding": encoding,
        "is_bigendian": 1 if bigendian else 0,
        "step": int(row.shape[1]),
        "data": np.ascontiguousarray(row).reshape(-1),
    }


def rgb_to_compressed_fields(rgb: np.ndarray, fmt: str = "jpeg", quality: int = 90) -> Dict[str, Any]:
    """Field values of a ``sensor_msgs/CompressedImage`` (less the header) holding ``rgb`` as JPEG or PNG."""
    bgr = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8)[:, :, ::-1])
    if fmt == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    elif fmt == "png":
        ok, buf = cv2.imencode(".png", bgr)
    else:
        raise ValueError(f"unsupported compressed format {fmt!r} (jpeg or png)")
    if not ok:
        raise ValueError(f"OpenCV failed to encode a {rgb.shape} image as {fmt}")
    return {"format": fmt, "data": buf.reshape(-1)}
