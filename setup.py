"""ament_python package that also installs with plain ``pip install -e .``."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "pdpp_ros"

with open("requirements/base.txt", encoding="utf-8") as f:
    INSTALL_REQUIRES = [line.strip() for line in f if line.strip() and not line.startswith("#")]
with open("requirements/ros.txt", encoding="utf-8") as f:
    ROS_WHEELS = [line.strip() for line in f if line.strip() and not line.startswith("#")]

CONSOLE_SCRIPTS = [
    "pdpp-data = pdpp_ros.cli:data_main",
    "pdpp-bag = pdpp_ros.cli:bag_main",
    "pdpp-train = pdpp_ros.cli:train_main",
    "pdpp-eval = pdpp_ros.cli:eval_main",
    "pdpp-replay = pdpp_ros.cli:replay_main",
    "pdpp-predictor = pdpp_ros.cli:predictor_main",
    # `ros2 run pdpp_ros predictor` looks for this name in lib/pdpp_ros.
    "predictor = pdpp_ros.cli:predictor_main",
]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/models", glob("models/*.pt") + glob("models/*.md")),
        (f"share/{PACKAGE}/bags", glob("bags/*.mcap") + glob("bags/*.md")),
        # rosbag2 folders (metadata.yaml + .mcap), one data_files entry per bag
        *[(f"share/{PACKAGE}/{d}", glob(f"{d}/*")) for d in sorted(p.rstrip("/") for p in glob("bags/*/"))],
    ],
    python_requires=">=3.10",
    install_requires=INSTALL_REQUIRES,
    extras_require={"ros": ROS_WHEELS},
    zip_safe=True,
    maintainer="pdpp_ros developers",
    maintainer_email="pdpp-ros@example.com",
    description="ParkDiffusion++ joint multi-agent prediction for automated parking, as a ROS 2 node.",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={"console_scripts": CONSOLE_SCRIPTS},
)
