<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for camera-size raw panoramas between processes on one host (ROS 2 Jazzy, rmw_fastrtps_cpp).

  Fast DDS's default shared-memory segment is 512 KB per process; a 2048 x 1024 rgb8 image is 6.3 MB, so
  best-effort samples of that size are fragmented and lost. This profile gives every participant a 64 MB
  segment (ten such frames in flight: both cameras, a few frames of history) and keeps UDPv4 for peers on
  other hosts. Load it in *every* process that exchanges the images, the camera driver's included:

      export FASTRTPS_DEFAULT_PROFILES_FILE=/path/to/psmnet_ros/config/fastdds_large_images.xml

  /dev/shm must have room for the segments (Docker's default of 64 MB does not: run with shm_size of 512 MB
  or more). See docs/ros.md, "Large images".
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>psmnet_shm_large</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
      <!-- a whole frame in one shared-memory message, not 64 KB fragments -->
      <maxMessageSize>16777216</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>psmnet_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="psmnet_large_images" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>psmnet_shm_large</transport_id>
        <transport_id>psmnet_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
