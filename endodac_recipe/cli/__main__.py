"""``python -m endodac_recipe.cli COMMAND ...``: the ``endodac`` command without the installed script."""

import sys

from endodac_recipe.cli import main

if __name__ == "__main__":
    sys.exit(main())
