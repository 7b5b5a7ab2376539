"""The closed loops (the kinematic scheme and the §5 cascade) behind one ``Loop`` interface,
their integrators and in-scan metrics, one rollout driver, and the config-to-pytree builders."""
