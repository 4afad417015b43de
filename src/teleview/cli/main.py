"""teleview's command line. Thin: parse, call the library, print. Heavy imports happen inside commands."""

from __future__ import annotations

import importlib
import os

import typer

from teleview.cli.errors import CliGroup

# teleview writes figures to files; never let pyplot pick a GUI backend (and abort without a display)
os.environ.setdefault("MPLBACKEND", "Agg")

app = typer.Typer(
    cls=CliGroup,
    name="teleview",
    help="Augmented Telepresence from multi-camera and lidar rigs: sources, recording, inspection, the demo, "
    "and the engineering tools (calibration, sync analysis, QoE studies).",
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode="rich",
)

# Each entry: module under teleview.cli that defines `register(app)`. A module adds its commands or groups.
COMMAND_MODULES = [
    "teleview.cli.sources_cmd",
    "teleview.cli.demo_cmd",
    "teleview.cli.views_cmd",
    "teleview.cli.sync_cmd",
    "teleview.cli.qoe_cmd",
    "teleview.cli.calib_cmd",
    "teleview.cli.transport_cmd",
    "teleview.cli.console_cmd",
    "teleview.cli.immersive_cmd",
    "teleview.cli.eval_cmd",
    "teleview.cli.rig_cmd",
]

for _name in COMMAND_MODULES:
    try:
        _module = importlib.import_module(_name)
    except ModuleNotFoundError as exc:
        if exc.name != _name:
            raise
        continue
    _module.register(app)


if __name__ == "__main__":
    app()
