# Geometry of a bird's-eye-view (BEV) feature grid, in the agent's sensor frame
# (REP 103: x forward, y left, z up). Tensors on this grid are (C, H, W) with
# H along y (row 0 = y_min) and W along x (column 0 = x_min).
# The z range is defined for a sensor mounted ref_sensor_height above ground:
# points of an agent whose sensor sits at sensor_height were shifted by
# (sensor_height - ref_sensor_height) in z before pillarization.

# Grid range in metres (x_min < x_max, y_min < y_max, z_min < z_max).
float32 x_min
float32 y_min
float32 z_min
float32 x_max
float32 y_max
float32 z_max

# Size of one input pillar (cell) in metres along x and y.
float32 cell_x
float32 cell_y

# Down-sampling factor of the feature map against the pillar grid
# (feature cell = stride * cell_x by stride * cell_y metres).
uint32 stride

# Sensor height in metres above ground for which z_min/z_max are defined.
float32 ref_sensor_height
