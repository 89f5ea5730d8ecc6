"""glob3r_ns: global structure-from-motion (Glob3R) for Nerfstudio users."""

__version__ = "0.1.0"
