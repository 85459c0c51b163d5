# F-Cooper (Chen et al., SEC 2019): element-wise max fusion (registered as "max"), no KD.
base: ../compact.yaml
name: fcooper
fusion: {method: max}
loss: {lambda_kd: 0.0}
