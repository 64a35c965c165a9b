"""spmt-rl: multiple-target PILCO."""
__version__ = "0.1.0"
