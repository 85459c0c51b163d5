# V2X-ViT (Xu et al., ECCV 2022): heterogeneous agent attention with delay encoding + multi-scale
# window attention (windows of 4 and 8 cells), one layer, no KD.
base: ../compact.yaml
name: v2xvit
fusion: {method: v2xvit, dim: 32, heads: 2, windows: [4, 8], layers: 1}
loss: {lambda_kd: 0.0}
# No KD and not early fusion: nothing needs the teacher, so none is built or trained.
train: {teacher_mode: "off"}
