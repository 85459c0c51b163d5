# V2VNet (Wang et al., ECCV 2020): pose-aware message passing, ConvGRU, 2 rounds, no KD.
base: ../bench_v2.yaml
name: v2vnet
fusion: {method: v2vnet, hidden: 32, rounds: 2}
loss: {lambda_kd: 0.0}
# No KD and not early fusion: nothing needs the teacher, so none is built or trained.
train: {teacher_mode: "off"}
