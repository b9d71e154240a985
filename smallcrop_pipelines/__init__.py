"""smallcrop: stereo images of small crops -> measurements, as a Dagster code location.

Importing this package is cheap: heavy libraries (open3d, torch, dagster) load only in the
modules that need them.
"""

__version__ = "0.1.0"
