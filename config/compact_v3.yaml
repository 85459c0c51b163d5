# Compact V2X-AHD, v3 (issue 8): compact_v2's model and data, with the two assignment fixes
# that compact_v2's model card found and had not trained with. Same weights' shapes, so a run
# starts from checkpoints/compact_v2.pt (train.init_from) rather than from scratch.
# - anchors.matching rotated: anchors and GT are matched by exact rotated BEV IoU. With the
#   axis-aligned "enclosing" boxes, the 45- and 135-degree anchors enclose the same square and
#   a long vehicle turned by 20 degrees still matches the 0-degree anchor, so the regression had
#   to learn large heading residuals; trucks and buses failed first on heading (median yaw
#   error 22 degrees among the matches at IoU 0.3-0.5).
# - head.dir_target anchor: the direction bin says whether the vehicle faces along its anchor
#   or against it, so no bin boundary runs through any anchor's matches (with "global" and
#   dir_offset pi/4 it runs through the 45-degree anchor's).
base: compact_v2.yaml
name: compact_v3
anchors:
  matching: rotated
head:
  dir_target: anchor
train:
  init_from: [checkpoints/compact_v2.pt]   # path from the repository root
  lr: 5.0e-4            # a fine-tune of compact_v2's weights, not a start from scratch
  # Two epochs (~4,750 iterations, ~2.3 h on 2 CPU cores): one at 5e-4, one at 5e-5. It fits one
  # session; a first 4-epoch attempt lost its resume state with the machine after 0.92 epoch.
  epochs: 2
  lr_step_epochs: 1
  val_every: 1
  val_max_samples: 200
