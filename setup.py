"""ament_python setup for byenc_ros."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "byenc_ros"

CONSOLE_SCRIPTS = {
    "simulate": "byenc_ros.cli.simulate:main",
    "build_map": "byenc_ros.cli.build_map:main",
    "trainer": "byenc_ros.cli.trainer:main",
    "evaluate": "byenc_ros.cli.evaluate:main",
    "mapper": "byenc_ros.nodes.mapper_node:main",
    "encoder": "byenc_ros.nodes.encoder_node:main",
    "association": "byenc_ros.nodes.association_node:main",
    "pipeline": "byenc_ros.nodes.pipeline:main",
    "play": "byenc_ros.cli.play:main",
    "listen": "byenc_ros.cli.listen:main",
}

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.xml")),
        (f"share/{PACKAGE}/msg_schemas", glob("msg_schemas/*.json")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="byenc_ros maintainers",
    maintainer_email="byenc-maintainers@example.com",
    description="BYE per-scene encoder object association for ROS 2.",
    license="Apache-2.0",
    # colcon test picks pytest when the "test" extra names it (colcon-core reads extras_require; setuptools
    # ignores tests_require, and colcon then falls back to unittest, which finds nothing)
    # "sim": the optional pybullet simulator (byenc_ros/sim, `simulate`); the tests simulate scenes too
    extras_require={"sim": ["pybullet"], "test": ["pytest", "pybullet", "mcap-ros2-support"]},
    entry_points={
        "console_scripts": [f"{name} = {target}" for name, target in CONSOLE_SCRIPTS.items()],
    },
)
