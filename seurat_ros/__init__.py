"""seurat_ros: depth from moving points (Seurat, CVPR 2025) for ROS 2."""

__version__ = "0.1.0"
