# Where2comm (Hu et al., NeurIPS 2022): confidence-selected sparse sharing, at most 30 % of each
# agent's cells per message (top_k_ratio), confidence-aware attention on the ego, no KD.
base: ../bench_v2.yaml
name: where2comm
fusion: {method: where2comm, threshold: 0.01, top_k_ratio: 0.3}
loss: {lambda_kd: 0.0}
# No KD and not early fusion: nothing needs the teacher, so none is built or trained.
train: {teacher_mode: "off"}
