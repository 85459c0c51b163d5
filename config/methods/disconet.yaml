# DiscoNet (Li et al., NeurIPS 2021): per-agent per-cell edge weights + distillation from the
# early-fusion teacher (the detector's KD term, lambda_kd 1, same temperature as V2X-AHD).
base: ../bench_v2.yaml
name: disconet
fusion: {method: disconet, hidden: 32}
loss: {lambda_kd: 1.0}
