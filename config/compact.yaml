# Compact V2X-AHD for CPU training and the demo; same code path and method as paper.yaml.
# Range 102.4 m x 51.2 m on 0.8 m pillars (128 x 64) and feature cells of 1.6 m at neck stride 2
# (64 x 32), the same 1.6 m anchor spacing as the paper (0.4 m x stride 4). Narrow channels and
# one SubM layer per stage, so that a training step costs ~0.3 s of one core (batch 2,
# measured with process time on the benchmark scenes) instead of several seconds.
base: paper.yaml
name: compact
grid:
  x_range: [-51.2, 51.2]
  y_range: [-25.6, 25.6]
  voxel: [0.8, 0.8]
pillars:
  max_pillars: 12000
  pfn_channels: 32
student:
  stage_channels: [16, 32, 64, 64]
  stage_layers: [1, 1, 1, 1]
  dense_channels: 64
  dense_layers: 1
  neck_channels: 96
  neck_stride: 2
teacher:                 # asymmetric: one more dense layer than the student
  stage_channels: [16, 32, 64, 64]
  stage_layers: [1, 1, 1, 1]
  dense_channels: 64
  dense_layers: 2
  neck_channels: 96
  neck_stride: 2
compression:
  ratio: 8               # 96 -> 12 channels on the wire (ratio 32 would leave 3)
fusion:
  method: msa
  dim: 64
  heads: 2
train:
  batch_size: 2
  augment_rotation_deg: 15.0
  num_workers: 1         # one loader process prefetches (bag reading ~0.1 s per sample)
