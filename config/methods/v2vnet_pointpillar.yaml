# v2vnet with the PointPillar backbone (dense BEV backbone of the peers) for the student.
base: v2vnet.yaml
name: v2vnet_pointpillar
student: {backbone: point_pillar}
