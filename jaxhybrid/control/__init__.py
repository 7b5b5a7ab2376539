"""The adaptive hybrid pose/force controller (paper §2–4), one module per law.

Control code never imports :mod:`jaxhybrid.plants`: it sees measured signals and
its own estimates only.
"""
