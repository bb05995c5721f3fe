"""fivebar-hil: hardware-in-the-loop harness for a 5-bar-linkage robot with a flexible last link."""
__version__ = "0.1.0"
