# Late fusion: the single-agent detector of none.yaml; each agent detects on its own cloud and the
# ego merges the boxes (rotated NMS). Evaluate with --fusion-mode late.
base: none.yaml
name: late
