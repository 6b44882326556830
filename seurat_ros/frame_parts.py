"""The pipeline's per-frame data: message payloads, the assembled frame on its way to the model
(`Work`) and the frame's metadata that travels through the lifter (`FrameMeta`)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

import seurat_ros.msg_adapters as ma
from seurat_ros.lk_support import inside_image


@dataclass
class Work:
    """One assembled frame on its way to the worker."""

    stamp: int
    arrival: float
    frame_id: str
    K: np.ndarray                   # (3, 3)
    height: int
    width: int
    ids: np.ndarray                 # (N,) uint32
    uv: np.ndarray                  # (N, 2) float32
    vis: np.ndarray                 # (N,) bool
    support: ma.TrackArrays | None  # (M,) ...
    gray: np.ndarray | None         # (H, W) uint8
    depth: np.ndarray | None        # (H, W) float32, NaN invalid


def valid_uv(uv: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N,) bool: finite u, v inside the image [-0.5, w-0.5] x [-0.5, h-0.5]."""
    return inside_image(uv, height, width)


class FrameMeta(NamedTuple):
    """What the pipeline knows of a frame beyond the lifter's input; it travels through the lifter
    as the opaque `FrameInput.meta` and comes back as `FrameOutput.meta`."""

    arrival: float | None   # time.monotonic() when the frame was complete
    frame_id: str           # camera_info's frame_id: the output's header.frame_id


class Framed(NamedTuple):
    """Payload of `image` / `depth`: the array and the message's frame_id (checked against camera_info's)."""

    data: np.ndarray
    frame_id: str


class Unused:
    """Marker payload: the topic arrived but is not used (image with use_image_support off)."""
