"""`python -m sparsekit` (and `torchrun -m sparsekit`) runs the command line."""

import sys

from sparsekit.cli import main

sys.exit(main())
