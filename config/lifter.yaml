# Parameters of the lifter (ros2 run seurat_ros lifter --ros-args --params-file lifter.yaml,
# or the launch file's params_file argument). '/**' matches the node in any namespace.
# These are the node's defaults; marked (dynamic) can also be set while it runs
# (ros2 param set /cam/lifter max_tracks 2000); the others are read at start-up.
# Generated from seurat_ros/config.py (python -m seurat_ros.config > config/lifter.yaml).
/**:
  ros__parameters:
    # frames per sliding window (W) [2..64]
    window: 8
    # frames between window starts (S), 1..window [1..64]
    stride: 4
    # window frame a through which the windows are chained: frame stride + a of a window is frame a of the next (0: the paper's, each window's first frame; 1-2 halve the drift of static points, cost accuracy and smoothness on moving cameras); at most window - 1 - stride, a larger value acts as that [0..63]
    chain_anchor: 0
    # supporting grid size (grid x grid tracks; the paper uses 24; 16 costs about two thirds of its model time) [1..128]
    support_grid: 16
    # refinement iterations of the model at inference; 0: the checkpoint's own (the shipped model is trained with 1; each iteration costs about the same) [0..16]
    iterations: 1
    # torch device for the model [cpu | cuda]
    device: "cpu"
    # model arithmetic: auto (bfloat16 weights on a CPU with AMX/AVX512-BF16, else float32), fp32, bf16 (autocast) or bf16_weights [auto | fp32 | bf16 | bf16_weights]
    precision: "auto"
    # also run every window time-reversed and average (more accurate on near-static cameras, twice the model time) (dynamic)
    symmetric: false
    # subtract the model's answer for the window held still (nothing moves: no depth change): auto (as the checkpoint was trained), on or off; on costs twice the model time [auto | on | off] (dynamic)
    still_reference: "auto"
    # under a still or only turning camera, subtract the model's error on the background near each track (still: no depth change; turning: the rotation's, fitted with the camera's intrinsics), and give a track that moves as the background does the background's depth ratio; decodes up to 128 supports, and each track occluded in the window as the background would move it, as extra queries (dynamic)
    background_reference: true
    # under a turning camera, fit one rotation per frame with camera_info's intrinsics before a homography: far less noisy, but it trusts K; turn off when camera_info is not calibrated (an assumed field of view) (dynamic)
    background_rotation: true
    # torch CPU threads; 0: torch's default [0..256]
    threads: 0
    # model checkpoint path; empty: the weights shipped in the package
    checkpoint: ""
    # metric depth from `depth`: causal (the ratios fused frame by frame with the depth source), or none [causal | none]
    metric: "causal"
    # kind of `depth`, picks the fusion's fitted noise levels: mono (a monocular depth network: scale flicker, smooth errors) or camera (a depth camera) [mono | camera]
    depth_source: "mono"
    # variance of a depth sample's log error after the frame's global scale; 0: the depth_source preset's [0.0..10.0]
    depth_noise: 0.0
    # variance of one frame's log depth-ratio increment error; 0: the preset's [0.0..10.0]
    ratio_noise: 0.0
    # reliability of the input subscriptions (sensor-data QoS by default) [best_effort | reliable]
    qos_reliability: "best_effort"
    # history depth of the input subscriptions [1..1000]
    qos_depth: 10
    # query tracks per frame; larger clouds are skipped [1..1048576] (dynamic)
    max_tracks: 4096
    # incomplete frames held while waiting for their messages [1..1024]
    max_pending: 8
    # frames queued for the model; beyond, the oldest are dropped [1..4096] (dynamic)
    queue_size: 16
    # track a supporting grid on `image` when `support_tracks` is not published
    use_image_support: true
    # seconds between /diagnostics messages [0.05..60.0] (dynamic)
    diagnostics_period: 1.0
    # seconds within which `depth` and `image` are matched to a frame's stamp (0: exact) [0.0..1.0]
    sync_slop: 0.0
    # seconds without input after which the frames still waiting are published (the stream ends there; the next frame starts a new chain); 0: never [0.0..3600.0]
    flush_after: 1.0
    # seconds of the sliding window that /diagnostics levels and rates come from [0.5..600.0]
    diagnostics_window: 5.0
    # /diagnostics is ERROR when input stops for this many seconds once it has started [0.1..3600.0]
    stale_after: 3.0
    # fx, fy, cx, cy from camera_info's p (rectified images, the ROS convention; k where p is all zero) or k [p | k]
    intrinsics: "p"
    # ignore a depth or image whose frame_id differs from camera_info's (counted); false: count and warn but use it (dynamic)
    strict_frame_id: true
    # tracks in `points`: all (every track with a metric depth estimate) or visible (those that are also visible at the frame) [all | visible] (dynamic)
    points_filter: "all"
