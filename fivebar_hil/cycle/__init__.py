"""The supervised control cycle and the hardware ports it runs on (CAN, bus-less simulation, log replay)."""
