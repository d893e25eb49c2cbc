"""tvf_mesh: fully distributed adaptive output time-varying formation control."""

__version__ = "0.1.0"
