"""``python -m spmt_rl.experiments``: the ``spmt-rl`` command."""

import sys

from .cli import main

sys.exit(main())
