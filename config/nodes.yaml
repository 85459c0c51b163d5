# ROS 2 parameters of the v2x_ahd_ros nodes (rclpy --params-file). Keys are `/**/<node>:` so they
# also match nodes started in a namespace. Per-agent values (agent_id, agent_type,
# sensor_height, ego_id, agents, checkpoint) are usually given on the command line or by
# v2x-ahd-launch from the bag's agent list:
#   python -m v2x_ahd_ros.nodes.encoder_node --ros-args --params-file config/nodes.yaml \
#       -p agent_id:=cav_1 -p sensor_height:=1.8 -p checkpoint:=checkpoints/compact.pt
/**/encoder_node:
  ros__parameters:
    agent_id: ""                 # required, e.g. cav_0 / rsu_0
    agent_type: 0                # 0 vehicle, 1 infrastructure
    sensor_height: 1.8           # m above ground (height normalization before the model)
    mode: intermediate           # intermediate (features) | late (boxes) | early (raw cloud)
    checkpoint: ""               # v2x_ahd/1 checkpoint (not needed in early mode)
    device: auto                 # auto (CUDA when available) | cpu | cuda | cuda:N
    threads: 1                   # torch CPU threads per node (0: torch default); with several
                                 # nodes on a few shared cores, 1 each avoids thread contention
    points_topic: ""             # default /<agent>/lidar/points
    pose_source: pose            # pose (PoseStamped on pose_topic) | tf (map -> frame_id on tf_topic)
    pose_topic: ""               # default /<agent>/pose
    tf_topic: /tf
    frame_id: ""                 # default <agent>/lidar
    world_frame_id: map
    feature_topic: ""            # default /<agent>/feature (intermediate)
    detections_topic: ""         # default /<agent>/detections_local (late)
    shared_points_topic: ""      # default /<agent>/shared_points (early)
    shared_pose_topic: ""        # default /<agent>/shared_pose (late, early)
    qos_depth: 32                # cloud subscription: sensor-data QoS, keep last N (a flood of
                                 # bad clouds must not push good sweeps out while one is encoded;
                                 # the middleware may hold up to N samples of the largest size)
    pose_qos_depth: 50
    out_qos_depth: 5
    max_points: 200000           # larger clouds are subsampled deterministically to this many
                                 # (from the raw buffer, before conversion)
    max_cloud_bytes: 64000000    # clouds with more data bytes are refused unread (0: no limit)
    max_queued_clouds: 2         # converted clouds waiting for the model; more: oldest dropped
    pose_tolerance_s: 0.02       # nearest pose within this of the cloud stamp is used
    pose_wait_s: 0.2             # a cloud waits this long for its pose, then: drop missing_pose
    future_tolerance_s: 0.5      # stamps further ahead of the node clock: drop (< 0 disables)
    poll_period_s: 0.05
    diagnostics_period_s: 1.0
    warn_period_s: 2.0           # throttle: one warning per drop reason per period

/**/fusion_node:
  ros__parameters:
    ego_id: ""                   # required, e.g. cav_0
    mode: intermediate           # intermediate | late | early (match the encoders)
    checkpoint: ""               # required (model; grid and head thresholds in late mode)
    device: auto
    threads: 1
    agents: [""]                 # expected agents; [""] or [] = discover /<agent>/<suffix> topics
    discovery_period_s: 1.0
    wait_s: 0.05                 # wait this long after the ego's own input for the others
    max_age_s: 0.15              # others' stamps further than this from the ego sweep: stale
    comm_range: 70.0             # m, planar distance between sensors
    max_agents: 5                # ego included; the nearest are kept
    future_tolerance_s: 0.5
    ego_sensor_height: 1.8       # early/late modes (intermediate reads it from the ego feature)
    detections_topic: ""         # default /<ego>/detections
    markers_topic: ""            # default /<ego>/markers
    marker_lifetime_s: 0.3
    max_discovered_topics: 16    # subscriptions discovery may create (ego included); more: drop
    qos_depth: 30                # per agent topic, reliable keep last N (losses: dds_lost)
    poll_period_s: 0.01
    diagnostics_period_s: 1.0
    warn_period_s: 2.0
