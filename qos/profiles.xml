<?xml version="1.0" encoding="UTF-8"?>
<!-- AnomNOVIC-RT Fast DDS 2.9 XML profiles. What each profile is and why: qos/README.md.
     Profile names are mirrored in qos/include/anomnovic/qos/qos.hpp; keep them in sync. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <!-- UDPv4 on every interface, 4 MiB socket buffers: default buffers (212 KB) drop most
         ~1 MB camera frames (dds.md §6.4, reliability.md §2.3). Only the descriptor-level
         buffer sizes help; the kernel caps them at net.core.rmem_max / wmem_max. -->
    <transport_descriptor>
      <transport_id>anomnovic_udp</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
    <!-- Same, restricted to 127.0.0.1. Without multicast, discovery only reaches the
         initial peer's ports of participant ids 0 .. maxInitialPeersRange-1 (default 4): a
         host with more DDS participants (ROS nodes, or our own re-created participants,
         whose ids keep counting up within a process) would not discover us. 32 covers a
         typical robot's process count. -->
    <transport_descriptor>
      <transport_id>anomnovic_udp_lo</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
      <maxInitialPeersRange>32</maxInitialPeersRange>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
    <!-- Shared memory with a 4 MiB segment: the default 512 KiB segment silently drops
         1 MiB frames. -->
    <transport_descriptor>
      <transport_id>anomnovic_shm</transport_id>
      <type>SHM</type>
      <segment_size>4194304</segment_size>
    </transport_descriptor>
  </transport_descriptors>

  <!-- Participant: UDPv4 (4 MiB buffers) + SHM (4 MiB segment), like Fast DDS's builtin
       transports but sized for camera frames. -->
  <participant profile_name="anomnovic_participant">
    <rtps>
      <name>anomnovic</name>
      <useBuiltinTransports>false</useBuiltinTransports>
      <userTransports>
        <transport_id>anomnovic_shm</transport_id>
        <transport_id>anomnovic_udp</transport_id>
      </userTransports>
    </rtps>
  </participant>

  <!-- Loopback only: UDPv4 on 127.0.0.1 with 127.0.0.1 as initial peer, so that it discovers
       (and is discovered by) peers restricted to lo, e.g. ROS_LOCALHOST_ONLY=1 nodes and a
       Cyclone DDS bound to lo (dds.md P4). No SHM: one transport, no SHM files left behind. -->
  <participant profile_name="anomnovic_participant_loopback">
    <rtps>
      <name>anomnovic_loopback</name>
      <useBuiltinTransports>false</useBuiltinTransports>
      <userTransports>
        <transport_id>anomnovic_udp_lo</transport_id>
      </userTransports>
      <builtin>
        <initialPeersList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </initialPeersList>
      </builtin>
    </rtps>
  </participant>

  <!-- Camera reader (rt/camera/image_raw): BEST_EFFORT + VOLATILE requests the least, so it
       matches ROS sensor-data (BE) and default (RELIABLE) publishers. KEEP_LAST 1: only the
       newest frame matters. PREALLOCATED_MEMORY_MODE with the bounded Image_ type
       (idl/local/BoundedImage.idl): frames above the cap are dropped before allocation.
       max_samples 2 + extra 1 bounds memory to 3 x 8 MiB. No deadline/liveliness: ROS
       publishers offer infinite, a reader asking for less would match nothing. -->
  <data_reader profile_name="anomnovic_camera_reader">
    <topic>
      <historyQos>
        <kind>KEEP_LAST</kind>
        <depth>1</depth>
      </historyQos>
      <resourceLimitsQos>
        <max_samples>2</max_samples>
        <max_instances>1</max_instances>
        <max_samples_per_instance>2</max_samples_per_instance>
        <allocated_samples>2</allocated_samples>
        <extra_samples>1</extra_samples>
      </resourceLimitsQos>
    </topic>
    <qos>
      <reliability>
        <kind>BEST_EFFORT</kind>
      </reliability>
      <durability>
        <kind>VOLATILE</kind>
      </durability>
      <data_sharing>
        <kind>OFF</kind>
      </data_sharing>
    </qos>
    <historyMemoryPolicy>PREALLOCATED</historyMemoryPolicy>
  </data_reader>

  <!-- Detections writer (rt/anomnovic/detections): ROS default QoS (RELIABLE, VOLATILE,
       KEEP_LAST 10), so it matches default and sensor-data subscribers. Set explicitly: Fast
       DDS's own writer default is TRANSIENT_LOCAL, KEEP_LAST 1. Synchronous publishing and
       PREALLOCATED_WITH_REALLOC as rmw_fastrtps does; write() blocks at most 5 ms. -->
  <data_writer profile_name="anomnovic_detections_writer">
    <topic>
      <historyQos>
        <kind>KEEP_LAST</kind>
        <depth>10</depth>
      </historyQos>
    </topic>
    <qos>
      <reliability>
        <kind>RELIABLE</kind>
        <max_blocking_time>
          <sec>0</sec>
          <nanosec>5000000</nanosec>
        </max_blocking_time>
      </reliability>
      <durability>
        <kind>VOLATILE</kind>
      </durability>
      <publishMode>
        <kind>SYNCHRONOUS</kind>
      </publishMode>
      <data_sharing>
        <kind>OFF</kind>
      </data_sharing>
    </qos>
    <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
  </data_writer>

  <!-- Diagnostics writer (rt/diagnostics, 1 Hz): same as the detections writer (ROS default
       QoS, which diagnostic aggregators subscribe with). -->
  <data_writer profile_name="anomnovic_diagnostics_writer">
    <topic>
      <historyQos>
        <kind>KEEP_LAST</kind>
        <depth>10</depth>
      </historyQos>
    </topic>
    <qos>
      <reliability>
        <kind>RELIABLE</kind>
        <max_blocking_time>
          <sec>0</sec>
          <nanosec>5000000</nanosec>
        </max_blocking_time>
      </reliability>
      <durability>
        <kind>VOLATILE</kind>
      </durability>
      <publishMode>
        <kind>SYNCHRONOUS</kind>
      </publishMode>
      <data_sharing>
        <kind>OFF</kind>
      </data_sharing>
    </qos>
    <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
  </data_writer>
</profiles>
