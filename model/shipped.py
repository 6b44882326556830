"""Where the shipped weights are: `share/seurat_ros/weights/` of an install, or `model/weights/` of a checkout.

The repository keeps them in `model/weights/` (a source checkout and `pip install -e .` find them
next to this file); an install (`colcon build`, `pip install .`)
puts them in `<prefix>/share/seurat_ros/weights/`, found from where this module is installed, from
the Python prefix and from every prefix of `AMENT_PREFIX_PATH`.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE = "seurat_ros"
WEIGHTS_FILE = "seurat.pt"
#: the weights in a source checkout
SOURCE_WEIGHTS = Path(__file__).resolve().parent / "weights" / WEIGHTS_FILE


def _install_prefixes() -> list[Path]:
    """<prefix> of <prefix>/lib/pythonX.Y/{site,dist}-packages/.../shipped.py, then sys.prefix, then AMENT_PREFIX_PATH."""
    out: list[Path] = []
    for here in (Path(__file__).absolute(), Path(__file__).resolve()):
        # however deep the package sits under site-packages (model/ or seurat_ros/model/)
        site = next((p for p in here.parents if p.name in ("site-packages", "dist-packages")), None)
        if site is not None and site.parent.parent.name == "lib":
            out.append(site.parent.parent.parent)
    out.append(Path(sys.prefix))
    out += [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return list(dict.fromkeys(out))


def weights_candidates() -> list[Path]:
    """Every place the shipped weights are looked for, in order."""
    return [SOURCE_WEIGHTS] + [p / "share" / PACKAGE / "weights" / WEIGHTS_FILE for p in _install_prefixes()]


def default_weights() -> Path:
    """The shipped checkpoint: the first candidate that exists (the checkout's path when none does)."""
    candidates = weights_candidates()
    return next((p for p in candidates if p.is_file()), candidates[0])
