"""ament_python package v2x_ahd_ros (metadata in setup.cfg, data files and entry points here)."""

from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "v2x_ahd_ros"
HERE = Path(__file__).resolve().parent


def _files(pattern: str) -> list[str]:
    # Relative paths: setuptools rejects absolute ones in data_files.
    paths = (Path(p) for p in glob(str(HERE / pattern)))
    return sorted(str(p.relative_to(HERE)) for p in paths if p.is_file())


data_files = [
    ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
    ("share/" + PACKAGE, ["package.xml"]),
    ("share/" + PACKAGE + "/config", _files("config/*")),
]
# The .msg texts are the single source of the interfaces: msgs.py registers them with rosbags.
for pkg_dir in sorted((HERE / "msg_schemas").iterdir()):
    if (pkg_dir / "msg").is_dir():
        rel = f"msg_schemas/{pkg_dir.name}/msg"
        data_files.append((f"share/{PACKAGE}/{rel}", _files(f"{rel}/*.msg")))

setup(
    packages=find_packages(exclude=["test", "test.*", "bench", "bench.*"]),
    data_files=data_files,
    entry_points={
        "console_scripts": [
            "v2x-ahd-sim = v2x_ahd_ros.sim.cli:main",
            "v2x-ahd-import-opv2v = v2x_ahd_ros.importer.opv2v:main",
            "v2x-ahd-export-opv2v = v2x_ahd_ros.importer.export_opv2v:main",
            "v2x-ahd-benchmark = v2x_ahd_ros.benchmark.cli:main",
            "v2x-ahd-import-bag = v2x_ahd_ros.importer.user_bag:main",
            "v2x-ahd-import-dair = v2x_ahd_ros.importer.dair:main",
            "v2x-ahd-train = v2x_ahd_ros.train.cli:main",
            "v2x-ahd-params = v2x_ahd_ros.model.params:main",
            "v2x-ahd-eval = v2x_ahd_ros.eval.cli:main",
            "v2x-ahd-play = v2x_ahd_ros.tools.play:main",
            "v2x-ahd-record = v2x_ahd_ros.tools.record:main",
            "v2x-ahd-bag-repair = v2x_ahd_ros.tools.bag_repair:main",
            "v2x-ahd-relay = v2x_ahd_ros.tools.relay:main",
            "v2x-ahd-launch = v2x_ahd_ros.tools.launch:main",
            "v2x-ahd-demo = v2x_ahd_ros.tools.demo:main",
            "v2x-ahd-keys = v2x_ahd_ros.tools.keys:main",
            "encoder_node = v2x_ahd_ros.nodes.encoder_node:main",
            "fusion_node = v2x_ahd_ros.nodes.fusion_node:main",
        ],
    },
)
