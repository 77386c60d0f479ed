"""``python -m lmmcodrive`` is the ``lmmcodrive`` command."""

from lmmcodrive.cli import entry

entry()
