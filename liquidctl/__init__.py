"""liquidctl: interactive localized liquid motion editing (Pan et al., SIGGRAPH Asia 2013)."""

__version__ = "0.1.0"
