"""`python -m flexserve` is the `flexserve` command."""

import sys

from flexserve.cli import main

sys.exit(main())
