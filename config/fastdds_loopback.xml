<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for a graph that runs on one computer (the robot's): every participant
  talks over shared memory only (no UDP socket, no loopback copies through the kernel).
  Use: export FASTRTPS_DEFAULT_PROFILES_FILE=<path>/config/fastdds_loopback.xml before
  starting the nodes (every process of the graph must use it: a participant with
  shared memory only cannot reach one on another host or one with UDP only).
  Data sharing (zero copy) needs bounded message types; sensor_msgs/JointState is not
  bounded, so it does not apply. Measured effect: docs/latency.md.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>bitnaza_shm</transport_id>
        <type>SHM</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="bitnaza_loopback_shm" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>bitnaza_shm</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
