# F-Cooper (Chen et al., SEC 2019): element-wise max fusion (registered as "max"), no KD.
base: ../bench_v2.yaml
name: fcooper
fusion: {method: max}
loss: {lambda_kd: 0.0}
# No KD and not early fusion: nothing needs the teacher, so none is built or trained.
train: {teacher_mode: "off"}
