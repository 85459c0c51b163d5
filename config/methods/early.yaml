# Early fusion: the detector's teacher (encoder + head on the fused cloud of each ego) trained
# jointly with its detection loss. Evaluate with --fusion-mode early.
base: ../bench_v2.yaml
name: early
fusion: {method: max}
loss: {lambda_kd: 0.0}
# The teacher is this method's detector: it is built and trained (never teacher_mode off).
train: {teacher_mode: joint}
