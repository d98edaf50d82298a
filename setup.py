"""ament_python package loglio2_ros; installs with colcon on a ROS 2 Jazzy install and with plain pip.

With colcon, setup.cfg's install_scripts puts the console scripts in lib/loglio2_ros/ where
`ros2 run` looks. A plain pip install ignores install_scripts, so the same executables are also
shipped as data files under lib/loglio2_ros/ (see scripts/).
"""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "loglio2_ros"

ROS_WHEELS = [  # ROS 2 Jazzy from PyPI; a user with an apt-installed Jazzy does not need them
    "ros-jazzy-rclpy",
    "ros-jazzy-common-interfaces",
    "ros-jazzy-rmw-fastrtps-cpp",
]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    python_requires=">=3.10",
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml") + glob("config/*.rviz"))),
        (f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.py"))),
        (f"lib/{PACKAGE}", ["scripts/odom_node", "scripts/loglio2"]),
    ],
    install_requires=[
        "numpy>=1.24",
        "scipy>=1.10",
        "numba>=0.59",
        "rosbags>=0.10",
        "pyyaml>=6",
        "tqdm>=4.60",
        "matplotlib>=3.6",
        "setuptools",
    ],
    extras_require={
        "ros": ROS_WHEELS,
        "test": ["pytest>=7", "pytest-timeout>=2.1", "wheel"],  # wheel: the pip-layout test builds offline
        "bench": ["kiss-icp", "rko-lio", "genz-lio", "evalio", "se3-lio", "evo"],  # evalio: DLIO, LIO-SAM
    },
    zip_safe=True,
    maintainer="loglio2_ros developers",
    maintainer_email="loglio2@example.com",
    description="LOG-LIO2 LiDAR-inertial odometry for ROS 2 Jazzy in Python",
    license="GPL-2.0-only",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "odom_node = loglio2_ros.ros.odom_node:run",
            "loglio2 = loglio2_ros.cli:main",
        ],
    },
)
