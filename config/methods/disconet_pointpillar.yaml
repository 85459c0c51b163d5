# disconet with the PointPillar backbone (dense BEV backbone of the peers) for the student.
base: disconet.yaml
name: disconet_pointpillar
student: {backbone: point_pillar}
