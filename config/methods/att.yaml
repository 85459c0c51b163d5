# OPV2V attentive fusion (Xu et al., ICRA 2022): per-cell single-head self-attention, no KD.
base: ../compact.yaml
name: att
fusion: {method: att}
loss: {lambda_kd: 0.0}
