"""Plants: the simulated truth. Only the closed loop imports this package."""
