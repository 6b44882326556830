"""ament_python package: `ros2 run seurat_ros lifter` after `colcon build`; `pip install -e .` for development."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "seurat_ros"
#: top-level folders of the repository installed inside the package: model/ is `seurat_ros.model`,
#: msg_adapters/ is `seurat_ros.msg_adapters` (nothing generic lands at the top of site-packages)
NESTED = ("model", "msg_adapters")
PACKAGES = find_packages(include=[PACKAGE, PACKAGE + ".*"]) + [
    f"{PACKAGE}.{folder}{'.' + sub if sub else ''}" for folder in NESTED for sub in ["", *find_packages(where=folder)]]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=PACKAGES,
    package_dir={PACKAGE + "." + folder: folder for folder in NESTED},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/launch", glob("launch/*.py")),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml") + glob("config/*.xml")),
        # the shipped weights: found by seurat_ros.model.shipped.default_weights() in <prefix>/share/seurat_ros/weights
        ("share/" + PACKAGE + "/weights", glob("model/weights/*.pt") + glob("model/weights/*.json")
         + glob("model/weights/*.md")),
    ],
    install_requires=["setuptools", "numpy"],
    zip_safe=False,
    maintainer="seurat_ros maintainers",
    maintainer_email="maintainers@seurat-ros.invalid",
    description="Seurat depth-from-point-tracks lifter for ROS 2",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "lifter = seurat_ros.node:main",
            "seurat = seurat_ros.cli:main",
        ],
    },
)
