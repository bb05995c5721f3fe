"""Pure-math models: beam modes, the single flexible link, rigid and flexible 5-bar dynamics (no I/O)."""
