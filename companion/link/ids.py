"""Who is who on the link, in one place: the components the companion's log tells apart, and its link ids.

Component ids are pymavlink's (MAV_COMPONENT); the link id is the low 2 bits of a .tlog timestamp, which
pymavlink's reader exposes as `msg._link`: MAVProxy marks what it sent itself with 3, and so do we, so a
log tells the directions apart.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

AUTOPILOT_COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1  # the vehicle's flight controller: the one the companion flies
COMPANION_COMPONENT = mavlink.MAV_COMP_ID_OBSTACLE_AVOIDANCE  # the companion's own frames, as PX4-Avoidance sent them
MAVSDK_COMPONENT = mavlink.MAV_COMP_ID_PATHPLANNER  # MAVSDK's frames (arm, take-off, land): its companion-computer id

LINK_RECEIVED = 0  # a frame from the vehicle
LINK_JOURNAL = 2  # a record of the companion's own journal (companion.flight.journal): logged, never sent
LINK_SENT = 3  # a frame the companion (or MAVSDK through it) sent to the vehicle


def is_autopilot_heartbeat(msg, sysid: int | None = None) -> bool:
    """A HEARTBEAT of an autopilot (of system `sysid`, if given): what makes a sender the vehicle."""
    return (msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == AUTOPILOT_COMPONENT
            and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID and (sysid is None or msg.get_srcSystem() == sysid))
