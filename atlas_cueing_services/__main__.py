"""``python -m atlas_cueing_services``: the ``atlas-cueing`` command (how ``run`` starts its stages)."""

import sys

from .cli import main

sys.exit(main())
