"""``python -m crop_marl``: the ``crop-marl`` command line."""

import sys

from .cli import main

sys.exit(main())
