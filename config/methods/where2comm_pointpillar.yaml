# where2comm with the PointPillar backbone (dense BEV backbone of the peers) for the student.
base: where2comm.yaml
name: where2comm_pointpillar
student: {backbone: point_pillar}
