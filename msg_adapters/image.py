"""sensor_msgs/Image <-> numpy for rgb8, bgr8, mono8, 32FC1 and 16UC1, any `step` (row padding).

Colour convention: arrays are always RGB. `image_to_array` converts bgr8 to RGB, and
`make_image(..., "bgr8")` takes an RGB array and stores it in BGR order, so a round trip is the
identity for every encoding. Depth: REP-118, 32FC1 metres (NaN/Inf invalid), 16UC1 millimetres
(0 invalid). `is_bigendian` is honoured for the multi-byte encodings (the data is byte-swapped).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from seurat_ros.msg_adapters._buffer import as_int, data_view
from seurat_ros.msg_adapters.errors import MessageError

WHAT = "Image"

#: encoding -> (channels, little-endian dtype)
ENCODINGS: dict[str, tuple[int, np.dtype]] = {
    "rgb8": (3, np.dtype("u1")),
    "bgr8": (3, np.dtype("u1")),
    "mono8": (1, np.dtype("u1")),
    "32FC1": (1, np.dtype("<f4")),
    "16UC1": (1, np.dtype("<u2")),
}
COLOR_ENCODINGS = ("rgb8", "bgr8", "mono8")
DEPTH_ENCODINGS = ("32FC1", "16UC1")


def _encoding(msg: Any) -> str:
    enc = getattr(msg, "encoding", None)
    if not isinstance(enc, str):
        raise MessageError(f"{WHAT}: encoding is missing")
    if enc not in ENCODINGS:
        raise MessageError(f"{WHAT}: unsupported encoding '{enc}' (supported: {', '.join(ENCODINGS)})")
    return enc


def _raw(msg: Any, max_pixels: int | None) -> tuple[str, np.ndarray]:
    """(encoding, (H, W[, C]) native-order view or copy of the pixels)."""
    enc = _encoding(msg)
    channels, dt = ENCODINGS[enc]
    height = as_int(getattr(msg, "height", None), "height", WHAT)
    width = as_int(getattr(msg, "width", None), "width", WHAT)
    step = as_int(getattr(msg, "step", None), "step", WHAT)
    if max_pixels is not None and height * width > max_pixels:
        raise MessageError(f"{WHAT}: {width}x{height} pixels exceed the limit of {max_pixels}")
    row = width * channels * dt.itemsize
    if step < row:
        raise MessageError(f"{WHAT}: step {step} is less than width*{channels * dt.itemsize} bytes = {row} for {enc}")
    data = data_view(getattr(msg, "data", None), WHAT)
    need = step * height
    if data.size < need:
        raise MessageError(f"{WHAT}: data has {data.size} bytes, step*height needs {need}")
    big = bool(getattr(msg, "is_bigendian", 0)) and dt.itemsize > 1
    if height == 0 or width == 0:
        shape = (height, width) if channels == 1 else (height, width, channels)
        return enc, np.zeros(shape, dtype=dt.newbyteorder("="))
    rows = data[:need].reshape(height, step)[:, :row]  # (H, row) view without the padding
    rows = np.ascontiguousarray(rows)
    px = rows.view(dt.newbyteorder(">") if big else dt)  # (H, W*C)
    px = px.astype(dt.newbyteorder("="), copy=False)
    return enc, px.reshape((height, width) if channels == 1 else (height, width, channels))


def image_to_array(msg: Any, max_pixels: int | None = None) -> np.ndarray:
    """Pixels of an Image: (H, W, 3) uint8 **RGB** for rgb8 and bgr8 (bgr8 is converted), (H, W) uint8
    for mono8, (H, W) float32 for 32FC1, (H, W) uint16 for 16UC1 (values as stored)."""
    enc, px = _raw(msg, max_pixels)
    if enc == "bgr8":
        px = px[..., ::-1]
    return np.array(px, copy=not px.flags.owndata or not px.flags.writeable)


def image_to_rgb(msg: Any, max_pixels: int | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a colour image (rgb8, bgr8, mono8 replicated to three channels)."""
    enc = _encoding(msg)
    if enc not in COLOR_ENCODINGS:
        raise MessageError(f"{WHAT}: encoding '{enc}' is not a colour image (expected {', '.join(COLOR_ENCODINGS)})")
    px = image_to_array(msg, max_pixels)
    return np.repeat(px[:, :, None], 3, axis=2) if px.ndim == 2 else px


def image_to_gray(msg: Any, max_pixels: int | None = None) -> np.ndarray:
    """(H, W) uint8 grey of a colour image (ITU-R 601 luma for rgb8 / bgr8, as OpenCV's RGB2GRAY)."""
    enc = _encoding(msg)
    if enc not in COLOR_ENCODINGS:
        raise MessageError(f"{WHAT}: encoding '{enc}' is not a colour image (expected {', '.join(COLOR_ENCODINGS)})")
    enc, px = _raw(msg, max_pixels)
    if px.ndim == 2:
        return np.array(px)  # mono8: an owned copy (px may view the message's buffer)
    if px.size == 0:
        return np.zeros(px.shape[:2], np.uint8)  # an empty image (OpenCV refuses to convert it)
    import cv2  # 15x faster than the same weighted sum in numpy

    code = cv2.COLOR_BGR2GRAY if enc == "bgr8" else cv2.COLOR_RGB2GRAY
    return cv2.cvtColor(np.ascontiguousarray(px), code)


def depth_image_to_metres(msg: Any, max_pixels: int | None = None) -> np.ndarray:
    """(H, W) float32 metres, NaN where invalid (REP-118).

    32FC1: metres; NaN, +-Inf and values <= 0 are invalid. 16UC1: millimetres; 0 is invalid.
    """
    enc = _encoding(msg)
    if enc not in DEPTH_ENCODINGS:
        raise MessageError(f"{WHAT}: encoding '{enc}' is not a depth image (expected 32FC1 or 16UC1)")
    _, px = _raw(msg, max_pixels)
    if enc == "16UC1":
        out = px.astype(np.float32) / np.float32(1000.0)
        out[px == 0] = np.nan
        return out
    out = np.array(px, dtype=np.float32, copy=True)
    with np.errstate(invalid="ignore"):
        out[~(np.isfinite(out) & (out > 0))] = np.nan
    return out


def make_image(factory: Any, header: Any, array: np.ndarray, encoding: str, *, step: int | None = None) -> Any:
    """An Image of `array` in `encoding`, little-endian.

    rgb8 / bgr8: (H, W, 3) uint8 RGB (bgr8 stores the channels reversed); mono8: (H, W) uint8;
    32FC1: (H, W) float (stored float32); 16UC1: (H, W) integer in [0, 65535].
    `step` (bytes per row, >= the packed row) pads every row with zeros; default packed.
    """
    if encoding not in ENCODINGS:
        raise MessageError(f"{WHAT}: unsupported encoding '{encoding}' (supported: {', '.join(ENCODINGS)})")
    channels, dt = ENCODINGS[encoding]
    a = np.asarray(array)
    want = "(H, W, 3)" if channels == 3 else "(H, W)"
    if a.ndim != (3 if channels == 3 else 2) or (channels == 3 and a.shape[2] != 3):
        raise MessageError(f"{WHAT}: {encoding} needs an array of shape {want}, got {a.shape}")
    if dt.kind in "u" and a.dtype.kind not in "ub":
        if a.dtype.kind == "i" and a.size and (int(a.min()) < 0 or int(a.max()) > np.iinfo(dt).max):
            raise MessageError(f"{WHAT}: values out of range for {encoding}")
        if a.dtype.kind == "f":
            raise MessageError(f"{WHAT}: {encoding} needs integer pixels, got {a.dtype}")
    if encoding == "bgr8":
        a = a[..., ::-1]
    height, width = a.shape[:2]
    row = width * channels * dt.itemsize
    step = row if step is None else int(step)
    if step < row:
        raise MessageError(f"{WHAT}: step {step} is less than the packed row of {row} bytes")
    px = np.ascontiguousarray(a, dtype=dt).reshape(height, row // dt.itemsize if row else 0)
    if step == row:
        data = px.view(np.uint8).reshape(-1)
    else:
        buf = np.zeros((height, step), dtype=np.uint8)
        buf[:, :row] = px.view(np.uint8).reshape(height, row)
        data = buf.reshape(-1)
    return factory.image(header=header, height=height, width=width, encoding=encoding, is_bigendian=0,
                         step=step, data=data)
