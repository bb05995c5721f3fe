"""Analyses of runs and designs: identification, sweeps, bus load, timing statistics, stability."""
