"""The ``vcm`` command line (click). Only argument parsing and calls into the other packages."""

from vcm.cli.main import main

__all__ = ["main"]
