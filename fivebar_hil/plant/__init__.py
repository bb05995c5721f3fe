"""The plant simulator: CANopen slave devices on a bus, stepped in lockstep with SYNC."""
