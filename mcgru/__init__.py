"""mcgru: MC-GRU surrogate models for structural earthquake response (He & Zhang)."""

__version__ = "0.1.0"
