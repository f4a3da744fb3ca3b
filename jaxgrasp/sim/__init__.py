"""Physics simulation in MuJoCo MJX: validation of force tables and simulated field trials."""
