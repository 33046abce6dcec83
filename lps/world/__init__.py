"""The optical world: room, channel (line of sight, first reflections, ambient light), receiver trajectories
and the simulator that turns a receiver pose into the four QADA quadrant signals.

Modules: :mod:`lps.world.room`, :mod:`lps.world.channel`, :mod:`lps.world.trajectory`,
:mod:`lps.world.simulator` (and :mod:`lps.world.robot`, the line-following robot of §6.3).
"""

from lps.world.channel import Ambient, first_reflection_gain, lambertian_order, los_gain
from lps.world.room import Patches, Room
from lps.world.simulator import BeaconSignals, OpticalWorld, Rendered, WorldOptions
from lps.world.trajectory import (
    CircleTrajectory,
    Pose,
    StaticPose,
    Trajectory,
    WaypointTrajectory,
    as_trajectory,
    drone_path,
    trajectory_from_dict,
)

Receiver = StaticPose   # docs/architecture.md: "Receiver pose / Trajectory"

__all__ = [
    "Ambient",
    "BeaconSignals",
    "CircleTrajectory",
    "OpticalWorld",
    "Patches",
    "Pose",
    "Receiver",
    "Rendered",
    "Room",
    "StaticPose",
    "Trajectory",
    "WaypointTrajectory",
    "WorldOptions",
    "as_trajectory",
    "drone_path",
    "first_reflection_gain",
    "lambertian_order",
    "los_gain",
    "trajectory_from_dict",
]
