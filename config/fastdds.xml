<?xml version="1.0" encoding="UTF-8" ?>
<!--
  FastDDS participant profile for v2x_ahd_ros (rmw_fastrtps_cpp, FastDDS 2.14).
  Use:  export FASTRTPS_DEFAULT_PROFILES_FILE=<repo or share/v2x_ahd_ros>/config/fastdds.xml
  Why: with the default transports, large BEST_EFFORT messages (PointCloud2, BEV features of
  a few MB) are mostly lost. Shared memory with a 32 MB segment and 4 MB messages delivers them;
  UDPv4 is kept for discovery and for peers without shared memory, restricted to loopback.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>v2x_ahd_shm</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
      <maxMessageSize>4194304</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>v2x_ahd_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>

  <!-- Readers free sample buffers once taken (DYNAMIC_RESERVE) instead of keeping the largest
       sample ever received (rmw_fastrtps' PREALLOCATED_WITH_REALLOC): one 80 MB cloud must not
       stay resident. Applied when RMW_FASTRTPS_USE_QOS_FROM_XML=1 (ros_environment sets it). -->
  <data_reader profile_name="v2x_ahd_reader" is_default_profile="true">
    <historyMemoryPolicy>DYNAMIC</historyMemoryPolicy>
  </data_reader>
  <data_writer profile_name="v2x_ahd_writer" is_default_profile="true">
    <historyMemoryPolicy>DYNAMIC</historyMemoryPolicy>
  </data_writer>

  <participant profile_name="v2x_ahd_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>v2x_ahd_shm</transport_id>
        <transport_id>v2x_ahd_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
