"""``python -m uni6d_tv.cli``: the ``uni6d`` command, for ``torchrun`` and environments without the script."""

import sys

from . import main

sys.exit(main())
