# No fusion (ego only): a single-agent detector trained on each ego's own cloud
# (data.max_agents 1). Evaluate with --fusion-mode none.
base: ../bench_v2.yaml
name: none
fusion: {method: max}
loss: {lambda_kd: 0.0}
# No KD and not early fusion: nothing needs the teacher, so none is built or trained.
train: {teacher_mode: "off"}
data: {max_agents: 1}
