# att with the PointPillar backbone (dense BEV backbone of the peers) for the student.
base: att.yaml
name: att_pointpillar
student: {backbone: point_pillar}
