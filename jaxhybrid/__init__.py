"""jaxhybrid: adaptive passivity-based hybrid pose/force control as a batched JAX simulator."""
__version__ = "0.1.0"
