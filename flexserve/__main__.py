"""`python -m flexserve` is the `flexserve` command."""

import sys

from flexserve.cli import main

if __name__ == "__main__":  # not when a multiprocessing child imports the main module
    sys.exit(main())
