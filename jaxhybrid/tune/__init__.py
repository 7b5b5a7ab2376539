"""Gain tuning as a library: the gains in log space, the objective J with its per-draw
gradients, and the optax loop (the command that owns the run folder is :mod:`jaxhybrid.app.tune`)."""
