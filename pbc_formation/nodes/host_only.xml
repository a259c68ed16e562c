<?xml version="1.0" encoding="UTF-8" ?>
<!--
  pbc_formation: DDS on this host only (the default of every pbc_formation entry point).

  Fast DDS loads this file through FASTRTPS_DEFAULT_PROFILES_FILE, which pbc_formation sets,
  with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, only when the user has set none of
  ROS_AUTOMATIC_DISCOVERY_RANGE, ROS_STATIC_PEERS and FASTRTPS_DEFAULT_PROFILES_FILE
  (docs/security.md). Its default participant profile replaces the built-in transports
  (UDPv4 listening on 0.0.0.0) by one UDPv4 transport on the loopback interface: every
  socket that receives discovery or data listens on 127.0.0.1 only. The LOCALHOST range
  makes rmw_fastrtps add shared memory (host-local: the same /dev/shm) and discover peers
  on 127.0.0.1 only, without multicast; a shared-memory transport here would be a second one.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>pbc_formation_udpv4_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
      <!-- participants on this host reachable by discovery (rmw_fastrtps: 32 too) -->
      <maxInitialPeersRange>32</maxInitialPeersRange>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="pbc_formation_host_only" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>pbc_formation_udpv4_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
