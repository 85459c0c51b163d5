# Static description of one agent (connected vehicle or roadside unit).

# Agent type constants (same values as CooperativeFeature.agent_type).
uint8 AGENT_VEHICLE=0
uint8 AGENT_INFRASTRUCTURE=1

# Agent name, e.g. "cav_0" or "rsu_0".
string name

# AGENT_VEHICLE or AGENT_INFRASTRUCTURE.
uint8 agent_type

# The agent's LiDAR sensor frame, e.g. "cav_0/lidar".
string frame_id

# Topic of the agent's sensor_msgs/PointCloud2 sweeps, e.g. "/cav_0/lidar/points".
string points_topic

# Topic of the agent's geometry_msgs/PoseStamped sensor pose in map, e.g. "/cav_0/pose".
string pose_topic

# Height of the sensor above ground in metres.
float32 sensor_height
