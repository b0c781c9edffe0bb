"""``ovla-data capture``: bring images and robot episodes into shard sets."""

from __future__ import annotations

import typer

from ovla_data.cli import capture_camera, capture_phone, capture_robot, capture_sim

app = typer.Typer(help="Capture phone photos, camera snapshots, robot episodes or sim renders "
                       "into shard sets.", no_args_is_help=True)

app.command("sim")(capture_sim.sim)
app.command("phone")(capture_phone.phone)
app.command("camera")(capture_camera.camera)
app.command("robot")(capture_robot.robot)
