"""Sub-commands of the fivebar-hil CLI, one module each."""
