# One agent's compressed intermediate BEV feature map for one LiDAR sweep,
# shared with other agents for cooperative (intermediate) fusion.

# Agent type constants (also used by AgentInfo.agent_type).
uint8 AGENT_VEHICLE=0
uint8 AGENT_INFRASTRUCTURE=1

# Element type of the payload.
uint8 FLOAT16=1
uint8 FLOAT32=2

# Payload layout.
# ENCODING_DENSE: the whole C x H x W tensor, C-contiguous, little-endian.
# ENCODING_SPARSE_COO: reserved for a sparse encoding (not produced yet).
uint8 ENCODING_DENSE=0
uint8 ENCODING_SPARSE_COO=1

# stamp = stamp of the LiDAR sweep the feature was computed from;
# frame_id = the agent's sensor frame, e.g. "cav_1/lidar".
std_msgs/Header header

# Agent name, e.g. "cav_1" or "rsu_0".
string agent_id

# AGENT_VEHICLE or AGENT_INFRASTRUCTURE.
uint8 agent_type

# Pose of the agent's sensor (T_world_sensor) at header.stamp, in world_frame_id
# (position in metres, orientation as a unit quaternion).
geometry_msgs/Pose sensor_pose

# Frame of sensor_pose, normally "map".
string world_frame_id

# Height of the sensor above ground in metres.
float32 sensor_height

# Geometry of the grid the feature map lives on (sensor frame).
BevGrid grid

# Tensor shape (C, H, W): channels, rows along y, columns along x.
uint32[] shape

# FLOAT16 or FLOAT32.
uint8 dtype

# ENCODING_DENSE (or, later, ENCODING_SPARSE_COO).
uint8 encoding

# Tensor bytes, laid out as given by encoding, dtype and shape.
uint8[] payload

# Per-agent message counter, +1 per published feature (detects gaps and reordering).
uint64 sequence

# Fingerprint of the checkpoint that produced the feature; a receiver rejects
# features whose model_id differs from its own.
string model_id

# Name of the scheme that produced auth_tag (empty = unauthenticated), e.g. "hmac-sha256".
string auth_scheme

# Authentication tag over the message content (empty when auth_scheme is empty).
uint8[] auth_tag
