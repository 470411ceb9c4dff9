"""Reports: the tables and figures drawn from a results file (no simulation here)."""
