"""``python -m endodac_recipe.train``: the ``endodac train`` command (:mod:`endodac_recipe.cli.train`)."""

import sys

from endodac_recipe.cli.train import build_parser, main

__all__ = ["build_parser", "main"]

if __name__ == "__main__":
    sys.exit(main())
