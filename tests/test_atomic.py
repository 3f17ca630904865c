"""`sparsekit.atomic` is a leaf: every layer writes through it, so it may import none of them."""

from __future__ import annotations

import subprocess
import sys


def test_importing_the_atomic_writes_loads_no_other_sparsekit_module_than_the_errors():
    """Before, atomic writing lived in the recipe schema, which imports the data config: the
    data cache could only import it inside its functions, to break the cycle."""
    code = (
        "import sys, sparsekit.atomic\n"
        "print(*sorted(m for m in sys.modules if m.split('.')[0] in "
        "('sparsekit', 'numpy', 'matplotlib', 'torch')))"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert run.stdout.split() == ["sparsekit", "sparsekit.atomic", "sparsekit.errors"]
