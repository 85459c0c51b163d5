# v2xahd with the PointPillar backbone (dense BEV backbone of the peers) for the student.
base: v2xahd.yaml
name: v2xahd_pointpillar
student: {backbone: point_pillar}
