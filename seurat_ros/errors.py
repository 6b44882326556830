"""The one error family of seurat_ros: every error meant for the user is a `SeuratError`.

Its message is the one-line reason shown to the user. Two places turn it into that line: the
command line (`seurat_ros.cli.run_guarded`: `seurat COMMAND: error: <message>`, exit 1) and the
node (`seurat_ros.node.main`: `lifter: error: <message>`, exit `StartupError.exit_code`). Code
below them raises (or wraps into) these classes and never prints or exits itself.

This module imports nothing, so `seurat_ros.model` and `seurat_ros.msg_adapters` use it without
pulling in ROS or torch. Classes that replaced a built-in error keep it as a second base
(`MessageError`, `CheckpointError` and `ConfigError` are `ValueError`s), so existing
`except ValueError` clauses still catch them.
"""
from __future__ import annotations

__all__ = ["SeuratError", "ConfigError", "StartupError", "MessageError", "BagError", "CheckpointError"]


class SeuratError(Exception):
    """Bad input or an unusable environment; the message is the one-line reason shown to the user."""


class ConfigError(SeuratError, ValueError):
    """A configuration value (node parameter, command option, preset file) is unusable."""


class StartupError(SeuratError):
    """A one-line reason why the node cannot start (printed as `lifter: error: ...`).

    `exit_code` is the node's exit status for it: 2 (a bad parameter or argument, the default)
    or 1 (the environment: e.g. no rclpy).
    """

    def __init__(self, message: str = "", exit_code: int = 2) -> None:
        super().__init__(message)
        self.exit_code = int(exit_code)


class MessageError(SeuratError, ValueError):
    """A ROS message is malformed or unsupported; the text names the message type and the problem."""


class BagError(SeuratError):
    """A bag cannot be opened, read, decoded or written (`seurat_ros.bagio`); a read error's text
    starts with `bag PATH:`."""


class CheckpointError(SeuratError, ValueError):
    """A checkpoint file exists but cannot be loaded (not a seurat checkpoint, corrupt, or its
    config and weights do not fit the model). A missing file stays a `FileNotFoundError`."""
