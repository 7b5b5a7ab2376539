"""Monte-Carlo sweeps as a library: the uncertainty model, the block program, the chunk store,
the executor over devices, and the results' tables and statistics (the command that owns the
run folder is :mod:`jaxhybrid.app.sweep`)."""
