rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 86280000000
  files:
  - duration:
      nanoseconds: 86280000000
    message_count: 722
    path: band_trial3.mcap
    starting_time:
      nanoseconds_since_epoch: 0
  message_count: 722
  relative_file_paths:
  - band_trial3.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 0
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 720
    topic_metadata:
      name: /str/state
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 0
          sec: 0
        depth: 1000
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 0
          sec: 0
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 0
          sec: 0
        reliability: reliable
      serialization_format: cdr
      type: str_msgs/msg/TrunkState
      type_description_hash: 
        RIHS01_edfd89d25a6b1f92c7d503f48a2e1881d8c12cc55314d02999d94a2b3c20ccac
  - message_count: 2
    topic_metadata:
      name: /str/fault_injection
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 0
          sec: 0
        depth: 10
        durability: transient_local
        history: keep_last
        lifespan:
          nsec: 0
          sec: 0
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 0
          sec: 0
        reliability: reliable
      serialization_format: cdr
      type: str_msgs/msg/FaultInjection
      type_description_hash: 
        RIHS01_1739362ea6595ea5ae7beb3c97493e66e3573f409679bf50c6af05cee7c6d5d1
  version: 9
