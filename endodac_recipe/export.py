"""``python -m endodac_recipe.export``: the ``endodac export`` command (:mod:`endodac_recipe.cli.export`)."""

import sys

from endodac_recipe.cli.export import build_parser, main

__all__ = ["build_parser", "main"]

if __name__ == "__main__":
    sys.exit(main())
