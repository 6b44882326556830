"""`seurat` command line (CONTRACT §3).

Each sub-command lives in `seurat_ros/commands/<name>.py` and exposes
`add_arguments(parser)` and `run(args) -> int`. Modules are imported lazily so that
`seurat --help` and light commands stay fast (no torch import).
"""
from __future__ import annotations

import argparse
import importlib
import signal
import sys
from typing import Callable, Sequence

from seurat_ros.errors import SeuratError

#: sub-command -> one-line help
COMMANDS: dict[str, str] = {
    "synth": "write an evaluation bag from the synthetic world, ground truth included",
    "eval": "score a prediction bag against /gt/points of a ground-truth bag",
    "bench": "accuracy table of the model against the baselines on held-out scenes",
    "replay": "run the lifter pipeline over a bag and write /depth_ratios and /points",
    "train": "train the Seurat model on synthetic scenes",
    "perf": "speed benchmark of the model and the pipeline",
    "track": "track points in a video or image bag with a built-in OpenCV tracker",
    "plot": "pictures of a replayed bag (PNG and MP4)",
    "demo": "the README's demo: synth, replay, eval and plots on an embedded default",
}


def _load(name: str):
    return importlib.import_module(f"seurat_ros.commands.{name}")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="seurat", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, help_text in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only is None or only == name:
            try:
                _load(name).add_arguments(p)
            except ModuleNotFoundError as exc:  # command not implemented in this build
                if exc.name != f"seurat_ros.commands.{name}":
                    raise
                p.set_defaults(_missing=True)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    only = argv[0] if argv and argv[0] in COMMANDS else None
    parser = build_parser(only)
    args = parser.parse_args(argv)
    if getattr(args, "_missing", False):
        print(f"seurat {args.command}: error: not available in this build", file=sys.stderr)
        return 2
    return run_guarded(f"seurat {args.command}", lambda: _load(args.command).run(args))


def run_guarded(prog: str, fn: Callable[[], int | None]) -> int:
    """`fn()`'s exit code (None is 0); the one place the command line turns errors into a line on stderr:
    a `SeuratError` (any of `seurat_ros.errors`) -> `PROG: error: <message>`, exit 1; Ctrl-C ->
    `PROG: interrupted`, 130; SIGTERM (raised as `Terminated` so `with` blocks clean up) ->
    `PROG: terminated`, 143. Anything else is a bug and keeps its traceback."""
    old = _terminate_as_exception()
    try:
        return int(fn() or 0)
    except SeuratError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print(f"{prog}: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that every `with` block cleans up (no half-written OUT)."""


def _terminate_as_exception():
    def on_term(signum, frame):
        raise Terminated()

    try:
        return signal.signal(signal.SIGTERM, on_term)
    except ValueError:  # not the main thread: leave signals alone
        return None


if __name__ == "__main__":
    sys.exit(main())
