"""crplace: camera-radar place recognition on nuScenes-format data (command-line tool)."""

__version__ = "0.1.0"
