# ROS 2 parameters of the v2x_ahd_ros nodes (rclpy --params-file), with their defaults.
# GENERATED from v2x_ahd_ros/runtime/params.py by
#   python -m v2x_ahd_ros.runtime.params --write
# Edit the schema there, not this file; for your own deployment copy it and change
# values (`python -m v2x_ahd_ros.runtime.params --check-file my.yaml` checks a copy).
# Keys are `/**/<node>:` so they also match nodes started in a namespace. Per-agent
# values (agent_id, agent_type, sensor_height, ego_id, agents, checkpoint) are usually
# given on the command line or by v2x-ahd-launch from the bag's agent list.

/**/encoder_node:
  ros__parameters:
    # agent name, e.g. cav_0, rsu_0 [required]
    agent_id: ""
    # managed node: configure and activate itself at start (plain use); false: wait in
    # unconfigured for a lifecycle manager (what v2x-ahd-launch does by default)
    autostart: true
    # 0 vehicle, 1 infrastructure (goes into the feature message) [0..1]
    agent_type: 0
    # m above ground; points get z += sensor_height - ref_sensor_height before the model [0..100]
    sensor_height: 1.8
    # cooperation strategy: what the agent shares (docs/nodes.md, fusion modes) [early |
    # intermediate | late | none]
    mode: intermediate
    # v2x_ahd/1 checkpoint; required unless mode: early
    checkpoint: ""
    # torch device: auto (CUDA when available) | cpu | cuda | cuda:N
    device: auto
    # torch CPU threads (0: torch default); with several nodes on a few cores, 1 each avoids
    # contention [0..256]
    threads: 1
    # m, this agent's own car for the ego-footprint filter (a box on it is dropped,
    # on_ego_footprint); 0: the checkpoint's head.ego_footprint_lw [0..50]
    footprint_length: 0.0
    # m, see footprint_length [0..10]
    footprint_width: 0.0
    # m, the car's centre ahead of the sensor (with footprint_length > 0) [-25..25]
    footprint_center_x: 0.0
    # m, the car's centre left of the sensor [-5..5]
    footprint_center_y: 0.0
    # cloud topic (empty: /<agent>/lidar/points)
    points_topic: ""
    # pose: PoseStamped on pose_topic; tf: the chain world_frame -> sensor_frame from /tf +
    # /tf_static at the cloud's stamp [pose | tf]
    pose_source: pose
    # pose topic, pose_source: pose (empty: /<agent>/pose)
    pose_topic: ""
    # dynamic transforms (volatile), pose_source: tf
    tf_topic: /tf
    # static transforms (transient local, never expire), pose_source: tf
    tf_static_topic: /tf_static
    # how long dynamic transforms are kept behind the newest one of their edge [0.1..3600]
    tf_cache_s: 10.0
    # a cloud stamp this far outside the stored span of an edge uses the nearest transform (0:
    # interpolation only, as tf2) [0..10]
    tf_max_extrapolation_s: 0.0
    # the cloud's frame (empty: <agent>/lidar); with tf, the chain's child end
    sensor_frame: ""
    # frame the poses are in; with tf, the chain's root end
    world_frame: map
    # intermediate output (empty: /<agent>/feature)
    feature_topic: ""
    # late output (empty: /<agent>/detections_local)
    detections_topic: ""
    # early output (empty: /<agent>/shared_points)
    shared_points_topic: ""
    # late, early: matched pose (empty: /<agent>/shared_pose)
    shared_pose_topic: ""
    # cloud subscription: sensor-data QoS, keep last N (a flood of bad clouds must not push good
    # sweeps out while one is encoded; the middleware may hold up to N samples of the largest
    # size) [1..10000]
    qos_depth: 32
    # pose / tf subscriptions, keep last N [1..10000]
    pose_qos_depth: 50
    # outputs: reliable, keep last N [1..10000]
    out_qos_depth: 5
    # larger clouds are subsampled deterministically to this many (from the raw buffer, before
    # conversion) [1..1e+07; changeable at run time]
    max_points: 300000
    # clouds with more data bytes are refused unread (cloud_too_large; 0: no limit)
    # [0..4.61169e+18]
    max_cloud_bytes: 64000000
    # converted clouds waiting for the model (worker thread); more: the oldest is dropped
    # (queue_overflow) [1..1000]
    max_queued_clouds: 2
    # the nearest pose within this of the cloud stamp matches [0..10; changeable at run time]
    pose_tolerance_s: 0.02
    # a cloud waits this long for its pose, then: drop missing_pose [0..60; changeable at run
    # time]
    pose_wait_s: 0.2
    # stamps further ahead of the node clock are dropped (< 0 disables) [-1..3600; changeable at
    # run time]
    future_tolerance_s: 0.5
    # s; a stamp this far behind the last sweep is a clock jump (bag loop, restarted simulator):
    # state reset, counted clock_jump_back (< 0: never) [-1..3600; changeable at run time]
    clock_jump_s: 1.0
    # m; a pose this far from the constant-velocity prediction: that sweep is not shared
    # (pose_jump; < 0: no check) [-1..1e+06; changeable at run time]
    max_pose_jump_m: 2.0
    # worker poll that expires clouds still waiting for a pose [0.001..3600]
    poll_period_s: 0.05
    # s; the worker returns freed heap memory to the OS this often (glibc malloc_trim; bounds
    # resident memory under large clouds; 0: never) [0..3600]
    malloc_trim_period_s: 10.0
    # /diagnostics period [0.001..3600]
    diagnostics_period_s: 1.0
    # warning throttle: one warning per drop reason per period [0..3600]
    warn_period_s: 2.0
    # Ed25519 private key of this agent (v2x-ahd-keys generate AGENT; file mode 0600, a looser one
    # fails configure); empty: publish UNSIGNED (logged as an error), which fusion nodes requiring
    # signatures refuse
    signing_key: ""
    # m; a pose (topic or tf chain) farther from the map origin is refused (position_bound);
    # quaternions off unit norm by > 1e-3 are refused, never normalized [1..1e+12]
    max_position_m: 10000000.0

/**/fusion_node:
  ros__parameters:
    # ego agent, e.g. cav_0 [required]
    ego_id: ""
    # cooperation strategy; must match the encoders' [early | intermediate | late | none]
    mode: intermediate
    # managed node: configure and activate itself at start (plain use); false: wait in
    # unconfigured for a lifecycle manager (what v2x-ahd-launch does by default)
    autostart: true
    # v2x_ahd/1 checkpoint, required in every mode (model; grid and head thresholds in late mode)
    # [required]
    checkpoint: ""
    # torch device: auto (CUDA when available) | cpu | cuda | cuda:N
    device: auto
    # torch CPU threads (0: torch default) [0..256]
    threads: 1
    # m, this agent's own car for the ego-footprint filter (a box on it is dropped,
    # on_ego_footprint); 0: the checkpoint's head.ego_footprint_lw [0..50]
    footprint_length: 0.0
    # m, see footprint_length [0..10]
    footprint_width: 0.0
    # m, the car's centre ahead of the sensor (with footprint_length > 0) [-25..25]
    footprint_center_x: 0.0
    # m, the car's centre left of the sensor [-5..5]
    footprint_center_y: 0.0
    # expected agents (ego included or not); empty = the trust file's agents (with accept_unsigned
    # and no trust file: every agent whose topic is discovered)
    agents: [""]
    # topic discovery period [0.001..3600]
    discovery_period_s: 1.0
    # wait this long after the ego's own input for the others [0..60; changeable at run time]
    wait_s: 0.05
    # others' stamps further than this from the ego sweep are stale [0..60; changeable at run
    # time]
    max_age_s: 0.15
    # m, planar distance between the sensor poses [0..10000; changeable at run time]
    comm_range: 70.0
    # ego included; the nearest are kept [1..64; changeable at run time]
    max_agents: 5
    # stamps further ahead of the node clock are dropped (< 0 disables) [-1..3600; changeable at
    # run time]
    future_tolerance_s: 0.5
    # late / early modes (intermediate reads it from the ego's feature) [0..100]
    ego_sensor_height: 1.8
    # output (empty: /<ego>/detections)
    detections_topic: ""
    # output (empty: /<ego>/markers)
    markers_topic: ""
    # lifetime of every marker, on the viewer's clock from its arrival (bag time when played from
    # a bag); cover the sweep period (the demo uses 3 periods) [0.001..3600; changeable at run
    # time]
    marker_lifetime_s: 0.3
    # subscriptions discovery may create (ego included); more: refused, counted once each
    # (discovery_cap) [1..10000]
    max_discovered_topics: 16
    # s; an ego stamp this far back is a clock jump: state reset, counted clock_jump_back (< 0:
    # never) [-1..3600; changeable at run time]
    clock_jump_s: 1.0
    # per agent topic, reliable keep last N (losses: dds_lost) [1..10000]
    qos_depth: 30
    # s; frames are fused oldest first once the worker has taken every waiting message; a due
    # frame this much older than the newest due one is dropped (behind): a node slower than its
    # input fuses recent sweeps, not a backlog [0..3600; changeable at run time]
    max_lag_s: 1.0
    # worker poll that fires frames whose window has passed [0.001..3600]
    poll_period_s: 0.01
    # s; the worker returns freed heap memory to the OS this often (glibc malloc_trim; 0: never)
    # [0..3600]
    malloc_trim_period_s: 10.0
    # /diagnostics period [0.001..3600]
    diagnostics_period_s: 1.0
    # warning throttle: one warning per drop reason per period [0..3600]
    warn_period_s: 2.0
    # allowlist of agent keys (keys/trust.yaml of v2x-ahd-keys --dir keys generate cav_0 ...;
    # v2x-ahd-launch and the demo make it); required (configure fails without it) unless
    # accept_unsigned
    trust_file: ""
    # lab mode only: believe unsigned input (logged as an error at configure, counted
    # unsigned_accepted)
    accept_unsigned: false
    # a stamp this far behind the agent's newest accepted one is stale [0..3600]
    replay_window_s: 2.0
    # a stamp this far behind the node clock is stale (< 0: off, for replayed bags; set e.g. 1.0
    # on live sensors) [-1..3600]
    clock_window_s: -1.0
    # m; a shared pose farther from the map origin is refused (position_bound) [1..1e+12]
    max_position_m: 10000000.0
