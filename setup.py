"""ament_python package: `colcon build` installs the console scripts into lib/robust_backend."""
from setuptools import find_packages, setup

PACKAGE = "robust_backend"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "benchmarks"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", ["config/backend.yaml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="robust_backend developers",
    maintainer_email="dev@robust-backend.invalid",
    description="Robust pose-graph SLAM back-end (iSAM2 + SC / MM / DCS / RRR)",
    license="BSD-3-Clause",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "evaluate = robust_backend.tools.evaluate:main",
            "dataset_to_bag = robust_backend.tools.dataset_to_bag:main",
            "play_bag = robust_backend.tools.play_bag:main",
            "backend_node = robust_backend.live.node:main",
            "simulate_robot = robust_backend.tools.simulate_robot:main",
        ],
    },
)
