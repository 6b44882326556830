"""The one error type for malformed ROS messages: `seurat_ros.errors.MessageError` (a `SeuratError`
and a `ValueError`), re-exported here; `seurat_ros.errors` imports nothing, so this package stays
free of ROS and torch."""
from __future__ import annotations

from seurat_ros.errors import MessageError

__all__ = ["MessageError"]
