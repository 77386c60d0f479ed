"""``python -m lmmcodrive`` is the ``lmmcodrive`` command."""

import sys

from lmmcodrive.cli import main

sys.exit(main())
