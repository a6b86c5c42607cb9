"""``python -m endodac_recipe.evaluate``: the ``endodac evaluate`` command (:mod:`endodac_recipe.cli.evaluate`)."""

import sys

from endodac_recipe.cli.evaluate import build_parser, main

__all__ = ["build_parser", "main"]

if __name__ == "__main__":
    sys.exit(main())
