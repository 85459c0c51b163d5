# fcooper with the PointPillar backbone (dense BEV backbone of the peers) for the student.
base: fcooper.yaml
name: fcooper_pointpillar
student: {backbone: point_pillar}
