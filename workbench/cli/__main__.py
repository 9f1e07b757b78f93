"""``python -m workbench.cli``: the same as ``dlo`` (what ``dlo reproduce`` runs its stages with)."""

import sys

from workbench.cli import main

sys.exit(main())
