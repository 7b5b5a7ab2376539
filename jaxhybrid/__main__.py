"""``python -m jaxhybrid``: the ``jaxhybrid`` command line (:mod:`jaxhybrid.app.cli`)."""
import sys

from .app.cli import main

sys.exit(main())
