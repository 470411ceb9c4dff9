"""Runs: scenario files, the run of a method on a seed, result files with their provenance, sweeps and the
command line."""
