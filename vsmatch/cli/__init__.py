"""The ``vsmatch`` command line (the console script ``vsmatch.cli:main``; ``python -m vsmatch.cli``).

``app`` holds the click group and the one place that turns errors into ``error: ...`` lines;
each other module adds its commands to it when imported.
"""
from vsmatch.cli import adapt, evaluation, export, pose, training  # noqa: F401 - they register their commands
from vsmatch.cli.app import main

__all__ = ["main"]
