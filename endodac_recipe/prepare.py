"""``python -m endodac_recipe.prepare``: the ``endodac prepare`` command (:mod:`endodac_recipe.cli.prepare`)."""

import sys

from endodac_recipe.cli.prepare import build_parser, main

__all__ = ["build_parser", "main"]

if __name__ == "__main__":
    sys.exit(main())
