# OPV2V attentive fusion (Xu et al., ICRA 2022): per-cell single-head self-attention, no KD.
base: ../bench_v2.yaml
name: att
fusion: {method: att}
loss: {lambda_kd: 0.0}
# No KD and not early fusion: nothing needs the teacher, so none is built or trained.
train: {teacher_mode: "off"}
