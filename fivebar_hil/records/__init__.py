"""What a run leaves behind: the run directory, cycles.csv and can.log, run.json, the summary."""
