"""Package discovery only (metadata and pins live in pyproject.toml).

- ``shared/cobotguard``: the library (robot table, interface, pure cores);
- ``services/<name>``: the service shells, installed as ``cobotguard_services.<name>``;
- ``training/cobotguard_train``: training pipelines (library + ``learn`` extra), run as ``cobotguard collect``.
Imports flow one way: library <- services, library <- training.
"""

from setuptools import find_packages, setup

library = find_packages("shared", include=["cobotguard", "cobotguard.*"])
training = find_packages("training", include=["cobotguard_train", "cobotguard_train.*"])
services = ["cobotguard_services" + p[len("services"):] for p in find_packages(".", include=["services", "services.*"])]
setup(
    packages=library + training + services,
    package_dir={
        "cobotguard": "shared/cobotguard",
        "cobotguard_train": "training/cobotguard_train",
        "cobotguard_services": "services",
    },
)
