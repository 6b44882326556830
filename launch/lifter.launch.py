"""Launch the Seurat lifter in a camera namespace.

    ros2 launch seurat_ros lifter.launch.py namespace:=/cam window:=8 stride:=4 device:=cuda

Topics are relative (camera_info, tracks, support_tracks, image, depth -> depth_ratios, points),
so `namespace` places the node next to the camera driver and the point tracker.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

ARGS = {
    "namespace": ("", "namespace of the camera topics"),
    "window": ("8", "frames per sliding window"),
    "stride": ("4", "frames between window starts"),
    "support_grid": ("16", "supporting grid size (grid x grid tracks; the paper uses 24)"),
    "iterations": ("1", "refinement iterations at inference (0: the checkpoint's own)"),
    "device": ("cpu", "cpu or cuda"),
    "precision": ("auto", "auto, fp32, bf16 or bf16_weights"),
    "symmetric": ("false", "average each window with its time-reversed run (2x model time)"),
    "checkpoint": ("", "model checkpoint (empty: the shipped weights)"),
    "metric": ("causal", "causal or none"),
    "depth_source": ("mono", "kind of the depth topic: mono (monocular network) or camera (depth camera)"),
    "qos_reliability": ("best_effort", "best_effort or reliable"),
}


def generate_launch_description() -> LaunchDescription:
    declared = [DeclareLaunchArgument(name, default_value=value, description=text)
                for name, (value, text) in ARGS.items()]
    lc = {name: LaunchConfiguration(name) for name in ARGS}
    node = Node(
        package="seurat_ros",
        executable="lifter",
        name="lifter",
        namespace=lc["namespace"],
        output="screen",
        emulate_tty=True,
        parameters=[{
            "window": ParameterValue(lc["window"], value_type=int),
            "stride": ParameterValue(lc["stride"], value_type=int),
            "support_grid": ParameterValue(lc["support_grid"], value_type=int),
            "iterations": ParameterValue(lc["iterations"], value_type=int),
            "device": ParameterValue(lc["device"], value_type=str),
            "precision": ParameterValue(lc["precision"], value_type=str),
            "symmetric": ParameterValue(lc["symmetric"], value_type=bool),
            "checkpoint": ParameterValue(lc["checkpoint"], value_type=str),
            "metric": ParameterValue(lc["metric"], value_type=str),
            "depth_source": ParameterValue(lc["depth_source"], value_type=str),
            "qos_reliability": ParameterValue(lc["qos_reliability"], value_type=str),
        }],
    )
    return LaunchDescription(declared + [node])
