"""The pipeline: config, the solve orchestrator, sweeps, distributed runs, outputs and force tables."""
