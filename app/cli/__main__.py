"""``python -m app.cli``: the ``badgetrack`` command."""

import sys

from app.cli.main import main

sys.exit(main())
