"""psmnet-ros: two-view room layout and relative pose from 360-degree panoramas, for ROS 2."""
import glob
import os

from setuptools import find_packages, setup

PACKAGE = "psmnet_ros"


def _data_files():
    files = [
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
    ]
    for folder in ("launch", "config"):
        found = sorted(glob.glob(os.path.join(folder, "*")))
        if found:
            files.append((os.path.join("share", PACKAGE, folder), found))
    return files


setup(
    name=PACKAGE,
    version="0.1.0",
    description="PSMNet two-view room layout estimation and pose refinement, as a ROS 2 node",
    license="Apache-2.0",
    python_requires=">=3.10",
    packages=find_packages(include=["psmnet_core", "psmnet_core.*", "psmnet_ros", "psmnet_ros.*"]),
    package_data={"psmnet_core": ["weights/*.pt", "configs/*.yaml"]},
    data_files=_data_files(),
    install_requires=["numpy", "opencv-python-headless", "shapely", "PyYAML", "tqdm", "torch"],
    extras_require={"ros": ["rosbags"]},
    zip_safe=True,
    entry_points={
        "console_scripts": [
            "psmnet-demo = psmnet_ros.demo_replay:main",
            "psmnet-synth = psmnet_core.synth.cli:main",
            "psmnet-infer = psmnet_core.infer_cli:main",
            "psmnet-export = psmnet_core.onnx_export:main",
            "psmnet-train = psmnet_core.experiments.train:main",
            "psmnet-eval = psmnet_core.experiments.evaluate:main",
            "psmnet-floorplan = psmnet_core.floorplan.cli:main",
            "psmnet-adapt = psmnet_core.adapt.cli:main",
            "psmnet-replay = psmnet_ros.replay:main",
            "psmnet_node = psmnet_ros.node:main",
            "psmnet_floorplan_node = psmnet_ros.floorplan_node:main",
        ],
    },
)
