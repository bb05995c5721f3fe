"""The machine the harness runs on: the local bus between processes, real-time set-up, BLAS threads."""
