"""The package list, which ``setup.cfg`` (all other metadata) cannot write: ``find:`` plus one mapped package.

``zoo_hyperparams/`` stays at the top of the repository, where users edit it, and is installed inside the package as
``sb3_vsimba/zoo_hyperparams/``, so that a non-editable install reads the same YAML (see
``sb3_vsimba.train.ZOO_HYPERPARAMS``).
"""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["sb3_vsimba", "sb3_vsimba.*"]), "sb3_vsimba.zoo_hyperparams"],
    package_dir={"sb3_vsimba.zoo_hyperparams": "zoo_hyperparams"},
    # The paper's published numbers that `sb3-vsimba report` compares with (sb3_vsimba.report).
    package_data={"sb3_vsimba.zoo_hyperparams": ["*.yml"], "sb3_vsimba": ["data/*.yaml"]},
)
