"""ament_python setup for deepc_ros (colcon on the machine, pip -e in the dev venv)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "deepc_ros"

# The seven executables of docs/design.md section 8 (contract).
EXECUTABLES = {
    "m545_sim": "deepc_ros.nodes.m545_sim:main",
    "data_collector": "deepc_ros.nodes.data_collector:main",
    "excitation": "deepc_ros.nodes.excitation:main",
    "deepc_controller": "deepc_ros.entry:deepc_controller",
    "build_hankel": "deepc_ros.entry:build_hankel",
    "deepc_tune": "deepc_ros.entry:deepc_tune",
    "deepc_demo": "deepc_ros.entry:deepc_demo",
}

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "benchmarks"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="deepc_ros maintainers",
    maintainer_email="deepc-ros@example.com",
    description="Data-enabled Predictive Control for the M545 walking excavator",
    license="BSD-3-Clause",
    tests_require=["pytest"],
    entry_points={"console_scripts": [f"{k} = {v}" for k, v in EXECUTABLES.items()]},
)
