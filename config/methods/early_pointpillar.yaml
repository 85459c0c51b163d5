# early fusion with the PointPillar backbone: the teacher (the early-fusion model) is PointPillar.
base: early.yaml
name: early_pointpillar
student: {backbone: point_pillar}
teacher: {backbone: point_pillar}
