"""``python -m emgps_casadi.cli``: the ``emgps`` command."""

import sys

from . import main

sys.exit(main())
