"""Procedural multi-agent V2X LiDAR scene generator (``v2x-ahd-sim``); numpy only, no ROS."""

from v2x_ahd_ros.sim.lidar import PRESETS, Scene, SensorModel, cast
from v2x_ahd_ros.sim.noise import NoiseConfig
from v2x_ahd_ros.sim.scenario import FrameData, Scenario, ScenarioConfig, write_scenario

__all__ = ["PRESETS", "FrameData", "NoiseConfig", "Scenario", "ScenarioConfig", "Scene",
           "SensorModel", "cast", "write_scenario"]
