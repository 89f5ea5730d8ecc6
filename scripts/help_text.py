"""The ``--help`` texts of our two commands, rendered once and kept beside ``cli.py``.

tyro builds a command's help from its config dataclasses, whose modules import torch: ~6 s on a
2-core CPU before the first line. ``cli.py`` (standard library only) prints the snapshot kept in
``scripts/help/`` instead when the call is exactly ``glob3r-ns reconstruct --help`` or
``ns-process-data glob3r --help``, and reads the option names and choices from it to reject a
misspelt nested option (``--pipeline.windw-size``) or a bad choice before torch is imported.
Any other call (``--help`` after a subcommand selector such as ``pipeline.frontend:pi3x``) is
answered by tyro itself.

The snapshot is rendered at ``WIDTH`` columns without colour; ``tests/test_cli.py`` renders it
again and fails when it is stale. Regenerate it after changing an option:

    .venv/bin/python -m glob3r_ns.scripts.help_text
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
from pathlib import Path

__all__ = ["COMMANDS", "HELP_DIR", "WIDTH", "render", "write_all"]

HELP_DIR = Path(__file__).resolve().parent / "help"
WIDTH = 80
COMMANDS = {
    "glob3r-ns-reconstruct.txt": ("glob3r-ns", ["reconstruct", "--help"]),
    "ns-process-data-glob3r.txt": ("ns-process-data", ["glob3r", "--help"]),
}
"""Snapshot file name -> (command, argv)."""


def render(command: str, argv: list[str]) -> str:
    """tyro's help of ``command argv`` as plain text at ``WIDTH`` columns."""
    if command == "glob3r-ns":
        from glob3r_ns.scripts.reconstruct import cli_main
    else:
        from glob3r_ns.scripts.process_data import cli_main
    buffer = io.TextIOWrapper(io.BytesIO(), encoding="utf-8")  # an encoding: rich draws its boxes
    saved = {k: os.environ.get(k) for k in ("COLUMNS", "NO_COLOR")}
    os.environ.update(COLUMNS=str(WIDTH), NO_COLOR="1")
    try:
        with contextlib.redirect_stdout(buffer), contextlib.suppress(SystemExit):
            cli_main(argv)
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    buffer.flush()
    return buffer.buffer.getvalue().decode("utf-8")


def write_all() -> list[Path]:
    """Render every snapshot into ``HELP_DIR``; the paths written."""
    HELP_DIR.mkdir(exist_ok=True)
    written = []
    for name, (command, argv) in COMMANDS.items():
        path = HELP_DIR / name
        path.write_text(render(command, argv), encoding="utf-8")
        written.append(path)
    return written


if __name__ == "__main__":
    for p in write_all():
        sys.stdout.write(f"wrote {p}\n")
