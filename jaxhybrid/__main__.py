"""``python -m jaxhybrid``: the ``jaxhybrid`` command line (:mod:`jaxhybrid.app.cli`)."""
from .app.cli import entry

entry()
