"""jaxgrasp-hand: a thin, safe serial driver for the Inspire RH56 hands (NumPy + pyserial only)."""

__version__ = "0.1.0"
