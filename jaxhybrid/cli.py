"""``python -m jaxhybrid.cli``: the ``jaxhybrid`` command line, kept at its old path (the
commands live in :mod:`jaxhybrid.app.cli`)."""
from .app.cli import entry, main  # noqa: F401  (main: the in-process form)

if __name__ == "__main__":
    entry()
