# v2xvit with the PointPillar backbone (dense BEV backbone of the peers) for the student.
base: v2xvit.yaml
name: v2xvit_pointpillar
student: {backbone: point_pillar}
