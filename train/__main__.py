"""``python -m train <command> …``: the ``kalpose`` command line without the installed script."""

import sys

from train.cli import main

if __name__ == "__main__":
    sys.exit(main())
