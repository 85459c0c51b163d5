"""colcon builds a workspace that contains this repository, and the bundled upstream interfaces
step aside where the environment already provides them.

colcon's crawler stops at a folder that is a package, and the repository root is one
(package.xml), so the interface packages below it are found only with an explicit base path:
    colcon build --base-paths src/v2x_ahd_ros src/v2x_ahd_ros/msg_schemas
(add `--packages-ignore vision_msgs tf2_msgs` where the environment already has those).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VENV = Path(sys.prefix)
BIN = Path(sys.executable).parent


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)  # children must set up LD_LIBRARY_PATH
    env.pop("PYTHONPATH", None)
    env.pop("COLCON_PREFIX_PATH", None)
    env["AMENT_PREFIX_PATH"] = str(VENV)  # rosidl finds its typesupports via the ament index
    env["CMAKE_PREFIX_PATH"] = str(VENV)
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    return env


def _run(cmd: list[str], cwd: Path, env: dict[str, str], timeout: float = 240) -> str:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, (
        f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    )
    return proc.stdout


def test_colcon_workspace_builds_interfaces_and_package(tmp_path: Path):
    ws = tmp_path / "ws"
    (ws / "src").mkdir(parents=True)
    (ws / "src" / "v2x_ahd_ros").symlink_to(REPO, target_is_directory=True)
    env = _env()
    colcon = str(BIN / "colcon")
    base = ["--base-paths", "src/v2x_ahd_ros", "src/v2x_ahd_ros/msg_schemas"]

    listed = _run([colcon, "list", "--names-only", *base], ws, env).split()
    assert sorted(listed) == ["tf2_msgs", "v2x_ahd_msgs", "v2x_ahd_ros", "vision_msgs"]

    # Build our interface package and the Python package. The venv already provides
    # vision_msgs/tf2_msgs, so they leave the workspace (--packages-ignore, the documented way
    # for an environment that has them); building them too would only add time.
    _run(
        [colcon, "--log-base", "log", "build", *base,
         "--packages-ignore", "vision_msgs", "tf2_msgs",
         "--event-handlers", "console_direct-", "--parallel-workers", "1",
         "--cmake-args", f"-DPython3_EXECUTABLE={sys.executable}", "-DBUILD_TESTING=OFF"],
        ws, env, timeout=300,
    )
    install = ws / "install"
    assert (install / "v2x_ahd_ros" / "lib" / "v2x_ahd_ros" / "encoder_node").is_file()
    assert (install / "v2x_ahd_ros" / "share" / "v2x_ahd_ros" / "package.xml").is_file()
    assert (install / "v2x_ahd_ros" / "share" / "v2x_ahd_ros" / "msg_schemas" / "v2x_ahd_msgs"
            / "msg" / "CooperativeFeature.msg").is_file()

    # A fresh shell that sources the workspace imports the messages from the colcon install.
    probe = (
        "import v2x_ahd_msgs.msg as m; from rclpy.serialization import serialize_message as s; "
        "f = m.CooperativeFeature(); f.payload = bytes(16); "
        "assert len(s(f)) > 16; print(m.__file__)"
    )
    out = _run(
        ["bash", "-c", f'source install/setup.bash && "{sys.executable}" -c "{probe}"'], ws, env
    )
    assert out.strip().startswith(str(install / "v2x_ahd_msgs")), out


def test_bundled_vision_msgs_step_aside_for_an_existing_install(tmp_path: Path):
    """With a real vision_msgs on AMENT_PREFIX_PATH the bundled copy configures to nothing."""
    other = tmp_path / "other_prefix"
    index = other / "share" / "ament_index" / "resource_index" / "packages"
    index.mkdir(parents=True)
    (index / "vision_msgs").write_text("")
    env = _env()
    env["AMENT_PREFIX_PATH"] = f"{other}{os.pathsep}{VENV}"
    build = tmp_path / "build"
    out = _run(
        [str(BIN / "cmake"), "-S", str(REPO / "msg_schemas" / "vision_msgs"), "-B", str(build),
         f"-DCMAKE_INSTALL_PREFIX={tmp_path / 'install'}", f"-DCMAKE_PREFIX_PATH={VENV}"],
        tmp_path, env,
    )
    assert f"vision_msgs is already provided by {other}" in out
    _run([str(BIN / "cmake"), "--install", str(build)], tmp_path, env)
    installed = [p for p in (tmp_path / "install").rglob("*") if p.is_file()] if (
        tmp_path / "install").exists() else []
    assert installed == [], installed
    shutil.rmtree(build)
