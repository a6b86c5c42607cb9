"""``python -m endodac_recipe.infer``: the ``endodac infer`` command (:mod:`endodac_recipe.cli.infer`)."""

import sys

from endodac_recipe.cli.infer import build_parser, main

__all__ = ["build_parser", "main"]

if __name__ == "__main__":
    sys.exit(main())
