"""Launch the Seurat lifter next to a camera driver and a point tracker.

    ros2 launch seurat_ros lifter.launch.py namespace:=/camera \\
        tracks:=/tracker/tracks depth:=aligned_depth_to_color/image_raw image:=color/image_rect \\
        camera_info:=color/camera_info points:=seurat/points use_sim_time:=true

Topics are relative (camera_info, tracks, support_tracks, image, depth -> depth_ratios, points,
debug_image): `namespace` places the node beside the camera, and each topic argument remaps one
of them (relative names resolve inside the namespace, absolute ones do not). Parameters come from
`params_file` (default: the package's config/lifter.yaml, the node's defaults), then from the
parameter arguments that are given (not empty), which win; their descriptions and types are the
node's own (`seurat_ros.config`, the one specification of the parameters). `fastdds_profile` is the Fast DDS profile the node runs with (default:
the package's config/fastdds_large_data.xml for image-sized messages; empty: the environment's);
the camera driver needs it too (README, "Large images over DDS").
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from seurat_ros.config import PARAMS

#: node parameters settable from the command line (their descriptions, defaults and types are the
#: node's: seurat_ros.config). Empty (the default): the value of `params_file` (whose defaults are the node's)
ARGS = ("window", "stride", "support_grid", "iterations", "device", "precision", "symmetric", "still_reference",
        "background_reference", "checkpoint", "metric", "qos_reliability", "points_filter", "intrinsics", "depth_source")
#: the node's topics, each a launch argument that remaps it (default: the name itself)
TOPICS = ("camera_info", "tracks", "support_tracks", "image", "depth", "depth_ratios", "points", "debug_image")
#: other launch arguments: name -> (default, description)
OTHER = {
    "namespace": ("", "namespace of the camera topics (and of the node)"),
    "use_sim_time": ("false", "take time from /clock (bag replay with ros2 bag play --clock)"),
    "params_file": ("", "parameters YAML (empty: the package's config/lifter.yaml)"),
    "fastdds_profile": ("default", "Fast DDS profile XML for the node (default: the package's "
                                   "config/fastdds_large_data.xml; empty: leave the environment as it is)"),
    "log_level": ("info", "debug, info, warn or error"),
}


def _description(name: str) -> str:
    """The node's description of parameter `name`, with its choices or range and its default."""
    p = PARAMS[name]
    default = str(p.default).lower() if p.type is bool else p.default
    bounds = p.bounds_text()
    return f"{p.text}" + (f" {bounds}" if bounds else "") + (f" (node default: {default})" if default != "" else "")


def _value(name: str, text: str):
    """A launch argument's text as the parameter's type (bool from true/false, as ros2 param does)."""
    kind = PARAMS[name].type if name in PARAMS else (bool if name == "use_sim_time" else str)
    if kind is bool:
        if text.lower() not in ("true", "false"):
            raise ValueError(f"launch argument {name}:={text} must be true or false")
        return text.lower() == "true"
    return kind(text)


def _lifter(context, *_args, **_kwargs):
    get = lambda name: LaunchConfiguration(name).perform(context)  # noqa: E731
    share = FindPackageShare("seurat_ros").perform(context)
    params_file = get("params_file") or f"{share}/config/lifter.yaml"
    overrides = {name: _value(name, get(name)) for name in ARGS if get(name) != ""}
    overrides["use_sim_time"] = _value("use_sim_time", get("use_sim_time"))
    profile = get("fastdds_profile")
    if profile == "default":
        profile = f"{share}/config/fastdds_large_data.xml"
    env = {"FASTDDS_DEFAULT_PROFILES_FILE": profile} if profile else {}
    remaps = [(topic, get(topic)) for topic in TOPICS if get(topic) != topic]
    return [Node(
        package="seurat_ros",
        executable="lifter",
        name="lifter",
        namespace=get("namespace"),
        output="screen",
        emulate_tty=True,
        parameters=[params_file, overrides],
        remappings=remaps,
        additional_env=env,
        ros_arguments=["--log-level", get("log_level")],
    )]


def generate_launch_description() -> LaunchDescription:
    declared = [DeclareLaunchArgument(name, default_value="", description=_description(name)) for name in ARGS]
    declared += [DeclareLaunchArgument(name, default_value=value, description=text)
                 for name, (value, text) in OTHER.items()]
    declared += [DeclareLaunchArgument(topic, default_value=topic, description=f"remap of the node's `{topic}` topic")
                 for topic in TOPICS]
    return LaunchDescription(declared + [OpaqueFunction(function=_lifter)])
