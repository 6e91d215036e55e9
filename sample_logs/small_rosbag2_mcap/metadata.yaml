rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 34130107000
  files:
  - duration:
      nanoseconds: 34130107000
    message_count: 622
    path: small_rosbag2_mcap.mcap
    starting_time:
      nanoseconds_since_epoch: 505492000
  message_count: 622
  relative_file_paths:
  - small_rosbag2_mcap.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 505492000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 622
    topic_metadata:
      name: /tracks
      offered_qos_profiles: []
      serialization_format: cdr
      type: vision_msgs/msg/Detection2DArray
      type_description_hash: 
        RIHS01_214274120007f4a683866481336b70310268cfa107aebe9d594a6acf75bda968
  version: 9
