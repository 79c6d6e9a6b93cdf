<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of the byenc_ros executables (used when FASTRTPS_DEFAULT_PROFILES_FILE is not set).
  Fast DDS sends a message over shared memory only when it fits the sender's segment (512 KB by default);
  larger ones (a 640x480 rgb8 image is 900 KB) go as UDP fragments, and best-effort readers lost 20-40 %
  of the images of a 10 Hz 640x480 replay that way. A 16 MB segment carries them all. UDP stays for
  discovery and other hosts, with 4 MB socket buffers: with the kernel's 208 KB default, a mapper on another
  host than the camera lost a frame's small messages (CameraInfo, pose) behind its images now and then
  (3 of 50 frames). The kernel caps them at net.core.rmem_max / wmem_max.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>byenc_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>byenc_udp</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="byenc_ros_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>byenc_shm</transport_id>
        <transport_id>byenc_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
