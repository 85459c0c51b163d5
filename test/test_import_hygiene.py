"""ROS stays at the edges: the core imports without rclpy, and the data side without torch."""

import subprocess
import sys

import pytest

NO_ROS = [
    "v2x_ahd_ros.config",
    "v2x_ahd_ros.geometry",
    "v2x_ahd_ros.pointcloud",
    "v2x_ahd_ros.msgs",
    "v2x_ahd_ros.bag.reader",
    "v2x_ahd_ros.bag.writer",
    "v2x_ahd_ros.sim.scenario",
    "v2x_ahd_ros.importer.opv2v",
    "v2x_ahd_ros.data.view",
    "v2x_ahd_ros.data.dataset",
    "v2x_ahd_ros.model.detector",
    "v2x_ahd_ros.model.checkpoint",
    "v2x_ahd_ros.eval.evaluator",
    "v2x_ahd_ros.train.trainer",
    "v2x_ahd_ros.features",
    "v2x_ahd_ros.strategy",
    "v2x_ahd_ros.model.inference",
    "v2x_ahd_ros.runtime.encoder_core",
    "v2x_ahd_ros.runtime.fusion_core",
    "v2x_ahd_ros.runtime.model_runner",
    "v2x_ahd_ros.runtime.profiling",
]
NO_TORCH = [
    "v2x_ahd_ros.config",
    "v2x_ahd_ros.geometry",
    "v2x_ahd_ros.pointcloud",
    "v2x_ahd_ros.bag.reader",
    "v2x_ahd_ros.bag.writer",
    "v2x_ahd_ros.sim.scenario",
    "v2x_ahd_ros.data.view",
    "v2x_ahd_ros.eval.evaluator",
    # The cooperation strategies and the node cores import torch only when they run a model.
    "v2x_ahd_ros.strategy",
    "v2x_ahd_ros.runtime.encoder_core",
    "v2x_ahd_ros.runtime.fusion_core",
    # Box post-processing is numpy (torch only for torch inputs).
    "v2x_ahd_ros.model.postprocess",
]


def _loaded_after_import(module: str) -> set[str]:
    code = f"import sys, {module}; print(' '.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(out.stdout.split())


@pytest.mark.parametrize("module", NO_ROS)
def test_core_modules_do_not_import_rclpy(module: str) -> None:
    loaded = _loaded_after_import(module)
    assert "rclpy" not in loaded, f"{module} pulls in rclpy"


@pytest.mark.parametrize("module", NO_TORCH)
def test_data_modules_do_not_import_torch(module: str) -> None:
    loaded = _loaded_after_import(module)
    assert "torch" not in loaded, f"{module} pulls in torch"
