"""Zenoh key expressions, all under ``atlas/<platform-id>/``: defined here and only here."""

from __future__ import annotations

ROOT = "atlas"
VEHICLE_STATE = "vehicle/state"
MOTION_COMMAND = "motion/command"
ACTUATOR_COMMAND = "actuator/command"
PLATFORM_STATE = "platform/state"  # queryable of the kinematics stage: where the drives are
ESTOP = "safety/estop"  # JSON {"estop": bool, "reason": str}; published and queryable by the api
STATUS = "status"
ALIVE = "alive"
CONFIG = "config"

STAGES = ("source", "cueing", "kinematics", "api")

#: zenoh encodings: the fixed binary layouts of atlas_cueing.messages, schema named
ENCODING_SCHEMA = {
    VEHICLE_STATE: "atlas-cueing/vehicle-state/v1",
    MOTION_COMMAND: "atlas-cueing/motion-command/v2",  # v2: with the horizon
    ACTUATOR_COMMAND: "atlas-cueing/actuator-command/v1",
}


def key(platform_id: str, *parts: str) -> str:
    """``atlas/<platform-id>/<parts...>``."""
    return "/".join((ROOT, platform_id, *parts))


def alive(platform_id: str, stage: str) -> str:
    return key(platform_id, ALIVE, stage)


def status(platform_id: str, stage: str) -> str:
    return key(platform_id, STATUS, stage)


def config(platform_id: str, section: str = "**") -> str:
    return key(platform_id, CONFIG, section)


def record_file_name(key_expr: str) -> str:
    """CSV file name for a recorded stream: the key with '/' as '_'."""
    return key_expr.replace("/", "_").replace("*", "all") + ".csv"
