"""Procedural multi-agent V2X LiDAR scene generator (``v2x-ahd-sim``); numpy only, no ROS."""

from v2x_ahd_ros.sim.lidar import PRESETS, Scene, SensorModel, cast
from v2x_ahd_ros.sim.noise import NoiseConfig
from v2x_ahd_ros.sim.scenario import FrameData, Scenario, ScenarioConfig, write_scenario
from v2x_ahd_ros.sim.vehicles import VehicleParts, vehicle_primitives

__all__ = ["PRESETS", "FrameData", "NoiseConfig", "Scenario", "ScenarioConfig", "Scene",
           "SensorModel", "VehicleParts", "cast", "vehicle_primitives", "write_scenario"]
