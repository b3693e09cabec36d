"""Ways of flying the service graph: the deterministic simulation, the in-process zenoh stack, the flight recorder."""
