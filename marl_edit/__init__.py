"""marl-edit: safety-critical scenario generation by RL-based scene editing."""

__version__ = "0.1.0"
