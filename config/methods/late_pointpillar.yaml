# late with the PointPillar backbone (dense BEV backbone of the peers) for the student.
base: late.yaml
name: late_pointpillar
student: {backbone: point_pillar}
