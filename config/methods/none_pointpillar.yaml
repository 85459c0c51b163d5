# none with the PointPillar backbone (dense BEV backbone of the peers) for the student.
base: none.yaml
name: none_pointpillar
student: {backbone: point_pillar}
