"""``python -m jaxhybrid.cli``: the ``jaxhybrid`` command line, kept at its old path (the
commands live in :mod:`jaxhybrid.app.cli`)."""
import sys

from .app.cli import main

if __name__ == "__main__":
    sys.exit(main())
