# Base of every benchmark method (config/methods/*.yaml, issue 9) on the detection-quality
# issue's data and trainer (recipe v2, generator 2): compact_v2's anchors (car/van and truck/bus
# sizes at 0/45/90/135 deg), z range, box limits, ego footprint filter, full-circle rotation of
# the whole scene and roadside units as egos; the v2 evaluation protocol. The one difference is
# the grid: compact.yaml's 0.8 m pillars and 1.6 m feature cells instead of 0.4 m / 0.8 m, so that
# a training step costs about a quarter and the 24 runs of the benchmark get enough iterations
# within its 8 hours of this 2-core machine (docs/methods.md, "Sizes and CPU cost"). With time to
# spare, `--set grid.voxel=[0.4,0.4] --set pillars.max_pillars=24000` gives compact_v2's grid.
base: compact_v2.yaml
name: bench_v2
grid:
  voxel: [0.8, 0.8]
pillars:
  max_pillars: 12000
