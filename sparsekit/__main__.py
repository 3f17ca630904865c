"""`python -m sparsekit` (and `torchrun -m sparsekit`) runs the command line."""

from sparsekit.cli import entry

entry()
