# v2x-ahd-import-bag mapping: your rosbag2 (mcap or sqlite3) -> this project's bag layout.
#   v2x-ahd-import-bag my_drive/ --mapping config/import_bag_example.yaml --out bags/my_drive_000
# Relative paths (labels.dir, labels.calib, labels.stamps_file) are relative to this file.

world_frame: map            # the world frame every sensor pose is expressed in (tf root side)
reference_agent: cav_0      # whose sweeps open the frames (default: the first agent)
sync_tolerance_ms: 50       # other agents' sweeps join the frame of the nearest reference sweep
tf_topics: [/tf]            # dynamic transforms (e.g. map -> odom -> base_link)
tf_static_topics: [/tf_static]   # fixed ones (base_link -> lidar, a roadside unit's mount)
max_extrapolation_ms: 0     # allow tf lookups this far past the recorded transforms

agents:
  - name: cav_0                          # the name in the layout (cav_N / rsu_N style)
    points_topic: /sensing/lidar/top/points
    sensor_frame: velodyne_top           # default: the clouds' header frame_id
    world_frame: map                     # default: world_frame above (another one is placed
                                         # in it through tf, e.g. a static map -> site edge)
    agent_type: vehicle                  # vehicle | infrastructure
    sensor_height: "tf:base_footprint"   # metres, "auto" (ground ring) or "tf:<ground frame>"
    intensity_scale: auto                # auto, or the divisor that maps intensity to [0, 1]
  - name: rsu_0
    points_topic: /rsu/lidar/points
    agent_type: infrastructure
    sensor_height: 5.2

labels:
  source: topic                # none | topic (Detection3DArray) | kitti | sustech
  topic: /perception/objects   # source: topic -- boxes in the header frame, at its stamp
  # source: kitti / sustech -- one file per sweep of labels.agent, in its LiDAR frame:
  # dir: labels/               # *.txt (KITTI) or *.json (SUSTechPOINTS), sorted by name
  # calib: calib/              # KITTI camera-frame labels: one calib .txt or a folder (same names)
  # kitti_frame: camera        # camera (KITTI's own) | lidar
  # agent: cav_0               # default: the reference agent
  # match: index               # index: file i <-> sweep first_sweep + i | stamps: stamps_file
  # first_sweep: 0
  # stamps_file: stamps.txt    # one stamp per label file (seconds or integer nanoseconds)
  classes:                     # annotation class -> layout class; unlisted classes are dropped
    Car: car
    Van: van
    Truck: truck
    Bus: bus
