<?xml version="1.0" encoding="UTF-8"?>
<!-- Benchmark comparison only (bench_wire_latency.py): UDPv4 only, no shared memory. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>bitnaza_udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="bitnaza_udp_only" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>bitnaza_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
