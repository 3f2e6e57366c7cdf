"""``python -m worker``: the job worker (see :mod:`worker.cli`)."""

import sys

from worker.cli import main

sys.exit(main())
