"""Master-side CANopen device drivers: the only place that knows COB-IDs, object indices and device units."""
