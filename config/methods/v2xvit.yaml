# V2X-ViT (Xu et al., ECCV 2022): heterogeneous agent attention with delay encoding + multi-scale
# window attention (windows of 4 and 8 cells), one layer, no KD.
base: ../bench_v2.yaml
name: v2xvit
fusion: {method: v2xvit, dim: 32, heads: 2, windows: [4, 8], layers: 1}
loss: {lambda_kd: 0.0}
# No KD and not early fusion: nothing needs the teacher, so none is built or trained.
# Simulated latency (train.latency_ms, docs/methods.md): each other agent 0-2 frames (0-200 ms)
# late, drawn per agent, so the delay encoding learns from the delays it meets at evaluation
# (the benchmark's latency_100ms/200ms conditions) and live; without it every training delay is
# 0. Cheap: +10 ms of bag reading per sample (sample bag, 0.010 -> 0.020 CPU s).
train: {teacher_mode: "off", latency_ms: [0, 200]}
