# Compact V2X-AHD, v2 (issue 8): every heading, every vehicle, cells fine enough for AP@0.7.
# Same code path and method as compact.yaml (which stays as it is: the shipped checkpoint
# loads from it). Changes, each a schema key whose default is the old behaviour:
# - grid: 0.4 m pillars (256 x 128) and neck stride 2 -> 0.8 m feature cells (128 x 64), half
#   the 1.6 m of compact.yaml; z range [-3, 3] in the height-normalized frame (ground at -1.8),
#   so a 4 m tall truck or bus (top at +2.2) is inside the grid and passes post-processing;
# - anchors: a car/van size and a truck/bus size, each at 0, 45, 90 and 135 deg (8 per cell);
#   the 45-degree anchors give a vehicle at 45 deg positive anchors by IoU (with 0/90 only, its
#   axis-aligned IoU with every anchor stays below neg_iou and only the forced one is positive);
# - head: boxes up to 14 m of footprint extent (a 13 m bus), the ego's footprint filter on;
# - training: rotation over the full circle with the whole labelled scene rotated before the
#   grid crop; roadside units take turns as the ego; the ego's own car is not in its GT.
base: compact.yaml
name: compact_v2
grid:
  x_range: [-51.2, 51.2]
  y_range: [-25.6, 25.6]
  z_range: [-3.0, 3.0]
  voxel: [0.4, 0.4]
pillars:
  max_pillars: 24000
  pfn_channels: 32
anchors:
  size_lwh: [4.4, 1.85, 1.7]         # car/van: the middle of the generator's car/van sizes
  z_center: -0.95                    # centre of a 1.7 m box on the ground at -1.8
  extra_sizes:
    - [9.5, 2.5, 3.3, -0.15]         # truck/bus: l 6.5-12.5 m, h 2.8-3.8 m
  rotations: [0.0, 0.7853981633974483, 1.5707963267948966, 2.356194490192345]
head:
  max_box_extent: 14.0
  ego_footprint_lw: [4.8, 2.0]
  ego_footprint_xy: [0.0, 0.0]       # the generator mounts the sensor over the box centre
data:
  ego_agents: all
  keep_ego_box: false
train:
  augment_rotation_deg: 180.0
  augment_full_scene: true
  val_protocol: v2                   # validation AP counts trucks and buses
