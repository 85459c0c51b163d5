# V2X-AHD (the paper): Spare Pillar student, MSA fusion, distillation from the early-fusion
# teacher (loss.lambda_kd 1, T = loss.kd_temperature). Evaluate with --fusion-mode intermediate.
base: ../bench_v2.yaml
name: v2xahd
