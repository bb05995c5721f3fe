"""The three ways a run is composed: on a CAN bus (session), bus-less (sim), from a recorded log (replay)."""
