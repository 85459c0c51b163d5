"""The one ROS boundary: message <-> numpy converters, all rclpy-free (messages duck-typed).

* :mod:`~v2x_ahd_ros.convert.stamps`: ``builtin_interfaces`` Time/Duration <-> int ns.
* :mod:`~v2x_ahd_ros.convert.pointcloud`: PointCloud2 <-> (N, 4) / structured arrays; the one
  PointCloud2 builder (:func:`~v2x_ahd_ros.convert.pointcloud.cloud_msg`).
* :mod:`~v2x_ahd_ros.convert.detections`: Detection3DArray <-> boxes (K, 7).
* :mod:`~v2x_ahd_ros.convert.poses`: PoseStamped / TransformStamped / TFMessage <-> 4x4.
* :mod:`~v2x_ahd_ros.convert.markers`: marker descriptions -> MarkerArray.
* The CooperativeFeature codec stays in ``v2x_ahd_ros.features`` (its message fill/read helpers
  use :mod:`~v2x_ahd_ros.convert.stamps`).
"""
