# Early fusion: the detector's teacher (encoder + head on the fused cloud of each ego) trained
# jointly with its detection loss. Evaluate with --fusion-mode early.
base: ../compact.yaml
name: early
fusion: {method: max}
loss: {lambda_kd: 0.0}
