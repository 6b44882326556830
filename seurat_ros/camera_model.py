"""What the lifter assumes about the camera, checked against what the messages say.

The lifter models a pinhole camera (fx, fy, cx, cy of `camera_info`; CONTRACT §1) whose image is
the one the tracks are in; `depth` and `image` must be registered to that image, so they carry
the same optical `frame_id`. Pure logic: the pipeline calls it and does the logging and counting.
"""
from __future__ import annotations

from typing import Callable

import seurat_ros.msg_adapters as ma

#: skip reason (a /diagnostics key under `skipped/`) for a depth or image whose frame_id is not camera_info's
SKIP_FRAME_ID = "frame_id_mismatch_{topic}"


def same_frame(camera_frame: str, other: str) -> bool:
    """True unless both frame ids are set and name different frames (a leading '/' is ignored, as tf2 does)."""
    a, b = camera_frame.lstrip("/"), other.lstrip("/")
    return not a or not b or a == b


def model_warnings(intr: ma.Intrinsics) -> list[tuple[str, str]]:
    """(key, text) for what a CameraInfo describes and the pinhole model leaves out."""
    out: list[tuple[str, str]] = []
    if intr.distortion:
        coeffs = ", ".join(f"{c:g}" for c in intr.distortion[:5]) + (", ..." if len(intr.distortion) > 5 else "")
        model = intr.distortion_model or "unnamed model"
        if intr.source == "p":
            text = (f"camera_info has non-zero distortion ({model}: {coeffs}); the intrinsics come from P, "
                    f"so the tracks must be in the rectified image (image_rect), else their depth is lifted "
                    f"with the wrong camera model")
        else:
            text = (f"camera_info has non-zero distortion ({model}: {coeffs}) and the intrinsics come from K "
                    f"(parameter intrinsics=k): distortion is not modelled, tracks on the raw image are lifted "
                    f"as if it were undistorted; rectify the image (image_proc) and use P instead")
        out.append(("distortion", text))
    if intr.roi is not None:
        x, y, w, h = intr.roi
        out.append(("roi", f"camera_info has a region of interest {w}x{h} at ({x}, {y}); it is ignored: "
                           f"u, v are taken as pixels of the full {intr.width}x{intr.height} image"))
    if intr.binning is not None:
        out.append(("binning", f"camera_info has binning {intr.binning[0]}x{intr.binning[1]}; it is ignored: "
                               f"u, v are taken as pixels of the {intr.width}x{intr.height} image"))
    return out


class CameraChecks:
    """One warning per kind (distortion, ROI, binning) for the life of the node, however often it recurs."""

    def __init__(self, warn: Callable[[str], None]) -> None:
        self._warn = warn
        self._said: set[str] = set()

    def intrinsics(self, intr: ma.Intrinsics) -> None:
        for key, text in model_warnings(intr):
            if key not in self._said:
                self._said.add(key)
                self._warn(text)
