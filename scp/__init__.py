"""scp: quasi-static inverse control of pneumatic soft continuum manipulators."""

__version__ = "0.1.0"
