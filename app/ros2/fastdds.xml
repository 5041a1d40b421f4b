<?xml version="1.0" encoding="UTF-8"?>
<!--
  The project's Fast DDS profile: every ROS 2 process of the project (the console on ros2 parts,
  `python -m app robots`, the tests, the benches) loads it through FASTDDS_DEFAULT_PROFILES_FILE
  unless the user set a profile file of their own (app/ros2/node.py).

  Why: Fast DDS's default shared-memory segment (about 0.5 MB) is smaller than one camera frame
  (mono8 1280x720 = 921,600 B, 16UC1 848x480 = 814,080 B): such frames are dropped between two
  processes on one machine. A 32 MB segment holds several frames of every camera topic while a slow
  reader catches up. UDPv4 (every interface, so a real robot on the network is still reached;
  ROS_AUTOMATIC_DISCOVERY_RANGE keeps discovery on this machine where wanted) carries whatever
  shared memory cannot (another machine, a peer without shared memory).
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>uav_console_shm</transport_id>
        <type>SHM</type>
        <segment_size>33554432</segment_size>
        <!-- a frame is one message: a shared-memory buffer must hold the biggest one whole -->
        <maxMessageSize>4194304</maxMessageSize>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>uav_console_udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="uav_console_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>uav_console_shm</transport_id>
          <transport_id>uav_console_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
