"""pytest-pbs: find and fix positional blind spots of robot manipulation policies."""

__version__ = "0.1.0"
