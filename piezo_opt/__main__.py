"""``python -m piezo_opt``: the ``piezo-opt`` command line."""

import sys

from piezo_opt.cli import main

if __name__ == "__main__":
    sys.exit(main())
