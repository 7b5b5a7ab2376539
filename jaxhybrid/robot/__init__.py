"""The robot: kinematics (DH chain, Jacobians, regressors), its MJCF, the small algebra they
share, and the measured signals (what crosses from the plant to the controller)."""
