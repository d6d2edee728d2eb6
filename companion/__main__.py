"""`python -m companion ...`: the same command line as the `companion` script."""

import sys

from companion.commands.cli import main

sys.exit(main())
