# No fusion (ego only): a single-agent detector trained on each ego's own cloud
# (data.max_agents 1). Evaluate with --fusion-mode none.
base: ../compact.yaml
name: none
fusion: {method: max}
loss: {lambda_kd: 0.0}
data: {max_agents: 1}
