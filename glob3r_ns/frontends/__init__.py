"""Frontends: the only pluggable stage (see ``base.Frontend``).

``FrontendConfig`` is the union of every frontend's config; tyro turns it into subcommands and
``make_frontend`` builds the frontend a config describes.
"""

from __future__ import annotations

from typing import Union

from glob3r_ns.frontends.base import Frontend
from glob3r_ns.frontends.classical import ClassicalFrontend, ClassicalFrontendConfig

__all__ = ["Frontend", "FrontendConfig", "make_frontend"]

FrontendConfig = Union[ClassicalFrontendConfig]


def make_frontend(config: FrontendConfig) -> Frontend:
    """The frontend described by ``config``."""
    if isinstance(config, ClassicalFrontendConfig):
        return ClassicalFrontend(config)
    raise TypeError(f"unknown frontend config {type(config).__name__}")
