"""ROS messages <-> numpy. Importable without a running ROS graph (works on rosbags messages too).

Readers work by attribute access on rclpy messages and on rosbags message objects alike; writers
take a factory (`ROSBAGS` or `rclpy_factory()`). Malformed input raises `MessageError`.
"""
from seurat_ros.msg_adapters.camera import INTRINSICS_SOURCES, Intrinsics, camera_info_to_intrinsics, make_camera_info
from seurat_ros.msg_adapters.cloud import (
    DATATYPE_DTYPE, FLOAT32, FLOAT64, INT8, INT16, INT32, POINTS_LAYOUT, RATIO_LAYOUT, TRACKS_LAYOUT,
    TRACKS_POINT_STEP, UINT8, UINT16, UINT32, TrackArrays, cloud_fields, cloud_to_array, make_cloud,
    make_points_cloud, make_ratio_cloud, make_tracks_cloud, read_tracks,
)
from seurat_ros.msg_adapters.errors import MessageError
from seurat_ros.msg_adapters.factory import ROSBAGS, MessageFactory, RclpyFactory, RosbagsFactory, rclpy_factory
from seurat_ros.msg_adapters.image import (
    COLOR_ENCODINGS, DEPTH_ENCODINGS, ENCODINGS, depth_image_to_metres, image_to_array, image_to_gray,
    image_to_rgb, make_image,
)
from seurat_ros.msg_adapters.stamps import ns_to_stamp, stamp_to_ns

__all__ = [
    "MessageError", "INTRINSICS_SOURCES", "Intrinsics", "camera_info_to_intrinsics", "make_camera_info",
    "TrackArrays", "cloud_fields", "cloud_to_array", "read_tracks", "make_cloud", "make_tracks_cloud",
    "make_ratio_cloud", "make_points_cloud", "DATATYPE_DTYPE", "INT8", "UINT8", "INT16", "UINT16", "INT32",
    "UINT32", "FLOAT32", "FLOAT64", "TRACKS_LAYOUT", "TRACKS_POINT_STEP", "RATIO_LAYOUT", "POINTS_LAYOUT",
    "ENCODINGS", "COLOR_ENCODINGS", "DEPTH_ENCODINGS", "image_to_array", "image_to_rgb", "image_to_gray",
    "depth_image_to_metres", "make_image",
    "ROSBAGS", "RosbagsFactory", "RclpyFactory", "MessageFactory", "rclpy_factory", "stamp_to_ns", "ns_to_stamp",
]
