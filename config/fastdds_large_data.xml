<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for image-sized messages (rmw_fastrtps_cpp, Fast DDS 3): the built-in transports
  (shared memory between processes of one host, UDP otherwise) with 64 MiB instead of the defaults.
  `sockets_size` sets the shared-memory segment of each participant (about 30 frames of 640x480
  colour + depth: a receiver starved of CPU for up to a second loses nothing; 16 MiB lost the odd
  frame on a busy 2-core machine) and its UDP socket buffers.

  Why: a participant's default shared-memory segment (512 KiB) cannot hold a 640x480 rgb8 image
  (921 kB) or depth image (1.2 MB); such messages go over UDP, where a burst of them overflows the
  socket buffers and the small messages of the same frame (tracks, camera_info) are lost with
  them. The segment belongs to the *publisher*: the camera driver, the depth driver or `ros2 bag
  play` need this profile as much as the lifter does. Each process that uses it maps 64 MiB of
  /dev/shm: give it to the processes that exchange images, not to every node.

      export FASTDDS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix seurat_ros)/share/seurat_ros/config/fastdds_large_data.xml

  Between hosts only UDP is used: raise the kernel's caps so that the socket buffers really grow
  (sudo sysctl -w net.core.rmem_max=67108864 net.core.wmem_max=67108864).
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <participant profile_name="seurat_large_data" is_default_profile="true">
      <rtps>
        <builtinTransports sockets_size="67108864">DEFAULT</builtinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
