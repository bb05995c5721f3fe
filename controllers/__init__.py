"""Pure control laws and trajectories: functions of (measurements, estimate, reference) -> torques."""
