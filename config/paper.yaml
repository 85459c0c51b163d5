# V2X-AHD as in the paper (Table 1 and Sec. 4): 704 x 192 pillar grid of 0.4 m, Spare Pillar
# teacher and student, neck 384 ch at stride 4 (176 x 48), compression ratio 32, MSA 384 -> 256
# with 3 heads, 2 anchors per cell, Adam 1e-3 x0.1 every 20 epochs for 60 epochs, T = 10.
# Every value not written here is the schema default in v2x_ahd_ros/config.py.
# z range: the paper writes [-1, 3]; the peers' configs (and this grid) use [-3, 1] in the
# height-normalized sensor frame (sensor at 1.8 m, ground at -1.8 m).
name: paper
grid:
  x_range: [-140.8, 140.8]
  y_range: [-38.4, 38.4]
  z_range: [-3.0, 1.0]
  voxel: [0.4, 0.4]
student:
  backbone: spare_pillar
  stage_channels: [32, 64, 128, 256]
  stage_layers: [2, 1, 1, 1]
  dense_channels: 256
  dense_layers: 2
  neck_channels: 384
  neck_stride: 4
teacher:
  backbone: spare_pillar
  stage_channels: [32, 64, 128, 256]
  stage_layers: [2, 2, 2, 2]
  dense_channels: 256
  dense_layers: 3
  neck_channels: 384
  neck_stride: 4
compression:
  ratio: 32
fusion:
  method: msa
  dim: 256
  heads: 3          # 256 / 3 is not an integer: 3 heads x 85 channels, W_o 255 -> 256
loss:
  kd_temperature: 10.0
train:
  epochs: 60
  lr: 0.001
  lr_step_epochs: 20
  lr_gamma: 0.1
