"""The shipped configuration files (package data, read with importlib.resources)."""
