"""Frontends: the only pluggable stage (see ``base.Frontend``).

``FrontendConfig`` is the union of every frontend's config; tyro turns it into subcommands
(``frontend:classical``, ``frontend:pi3x``) and ``make_frontend`` builds the frontend a config
describes.
"""

from __future__ import annotations

from typing import Annotated

import tyro

from glob3r_ns.frontends.base import Frontend
from glob3r_ns.frontends.classical import ClassicalFrontend, ClassicalFrontendConfig
from glob3r_ns.frontends.pi3x import Pi3XFrontendConfig, make_pi3x_frontend

__all__ = ["Frontend", "FrontendConfig", "make_frontend"]

FrontendConfig = (
    Annotated[ClassicalFrontendConfig, tyro.conf.subcommand("classical")]
    | Annotated[Pi3XFrontendConfig, tyro.conf.subcommand("pi3x")]
)


def make_frontend(config: ClassicalFrontendConfig | Pi3XFrontendConfig, executor=None) -> Frontend:
    """The frontend described by ``config`` (loads checkpoints for learned frontends).

    executor: where the frontend runs its per-image and per-pair jobs (``glob3r_ns.executor``;
    None: in this process, on demand)."""
    if isinstance(config, ClassicalFrontendConfig):
        return ClassicalFrontend(config, executor)
    if isinstance(config, Pi3XFrontendConfig):
        return make_pi3x_frontend(config, executor)
    raise TypeError(f"unknown frontend config {type(config).__name__}")
