"""The MAVLink messages the fleet and the twin exchange (MAVLink 2, pymavlink's common dialect).

Fleet -> twin, per UAV (its own system id, component 1):
- HEARTBEAT, 1 Hz and at once on a status change: type QUADROTOR, autopilot GENERIC,
  `system_status` ACTIVE (flying), STANDBY (arrived) or FLIGHT_TERMINATION (collided);
  `custom_mode` 0 following set-points, 1 holding position (failsafe or done).
- LOCAL_POSITION_NED, 20 Hz by default: `time_boot_ms` (the fleet's clock), x/y/z (m, NED),
  vx/vy/vz (m/s, NED).
- TIMESYNC replies: `tc1` = the fleet's clock (ns), `ts1` echoed.

Twin -> fleet, per UAV:
- SET_POSITION_TARGET_LOCAL_NED, once per control step: frame LOCAL_NED, `type_mask`
  `VELOCITY_ONLY` (position, acceleration, yaw and yaw rate ignored), vx/vy/vz (m/s, NED),
  `time_boot_ms` (the twin's clock; the fleet drops set-points older than the newest it took).
- HEARTBEAT, 1 Hz: type GCS, autopilot INVALID.
- TIMESYNC requests, 1 Hz: `tc1` = 0, `ts1` = the twin's clock (ns).

With `fleet.autopilot: px4` a UAV behaves as PX4 does in offboard control: HEARTBEAT from
autopilot PX4 with PX4's `custom_mode` (HOLD = AUTO.LOITER, or OFFBOARD) and the armed flag; it
follows set-points only in OFFBOARD, accepts COMMAND_LONG DO_SET_MODE to OFFBOARD only while
set-points stream in, leaves OFFBOARD for HOLD when they stop, and answers every COMMAND_LONG
with COMMAND_ACK. The twin (`twin.engage_offboard`) then sends COMMAND_LONG
COMPONENT_ARM_DISARM (arm) and DO_SET_MODE (OFFBOARD) to each UAV it streams set-points to and
that is not in OFFBOARD, again every `engage_retry_s` until its HEARTBEAT says OFFBOARD.

UDP carries one or more whole messages per datagram; `decode_datagram` parses one datagram on
its own, so a truncated or corrupted datagram cannot spoil the next.
"""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flock_torchrl import dynamics as dyn

# SET_POSITION_TARGET_LOCAL_NED type_mask bits: set = ignore that field
IGNORE_POSITION = 0b0000_0000_0111
IGNORE_VELOCITY = 0b0000_0011_1000
IGNORE_ACCELERATION = 0b0001_1100_0000
IGNORE_YAW = 0b0100_0000_0000
IGNORE_YAW_RATE = 0b1000_0000_0000
VELOCITY_ONLY = IGNORE_POSITION | IGNORE_ACCELERATION | IGNORE_YAW | IGNORE_YAW_RATE  # 3527

MODE_SETPOINT, MODE_HOLD = 0, 1  # HEARTBEAT custom_mode of a fleet UAV


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's HEARTBEAT `custom_mode` (px4_custom_mode.h: main mode in bits 16-23, sub mode in
    bits 24-31)."""
    return (main_mode << 16) | (sub_mode << 24)


PX4_MAIN_MODE_AUTO, PX4_MAIN_MODE_OFFBOARD, PX4_SUB_MODE_AUTO_LOITER = 4, 6, 3
PX4_OFFBOARD = px4_custom_mode(PX4_MAIN_MODE_OFFBOARD)
PX4_HOLD = px4_custom_mode(PX4_MAIN_MODE_AUTO, PX4_SUB_MODE_AUTO_LOITER)

STATUS_TO_MAV_STATE = {dyn.FLYING: mavlink.MAV_STATE_ACTIVE,
                       dyn.ARRIVED: mavlink.MAV_STATE_STANDBY,
                       dyn.COLLIDED: mavlink.MAV_STATE_FLIGHT_TERMINATION}
MAV_STATE_TO_STATUS = {v: k for k, v in STATUS_TO_MAV_STATE.items()}
UAV_COMPONENT = 1
TWIN_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER


class Encoder:
    """Packs messages as system `system_id`, counting the sequence number."""

    def __init__(self, system_id: int, component_id: int):
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)

    def pack(self, message: mavlink.MAVLink_message) -> bytes:
        data = message.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def uav_heartbeat(self, status: int, holding: bool) -> bytes:
        base_mode = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                     | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        return self.pack(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, base_mode,
            MODE_HOLD if holding else MODE_SETPOINT, STATUS_TO_MAV_STATE[int(status)], 3))

    def px4_heartbeat(self, status: int, custom_mode: int, armed: bool = True) -> bytes:
        base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return self.pack(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base_mode, custom_mode,
            STATUS_TO_MAV_STATE[int(status)], 3))

    def command_long(self, target_system: int, command: int, *params: float) -> bytes:
        values = [float(p) for p in params] + [0.0] * (7 - len(params))
        return self.pack(mavlink.MAVLink_command_long_message(
            target_system, UAV_COMPONENT, command, 0, *values))

    def arm(self, target_system: int) -> bytes:
        return self.command_long(target_system, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def set_mode_offboard(self, target_system: int) -> bytes:
        return self.command_long(target_system, mavlink.MAV_CMD_DO_SET_MODE,
                                 mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                 PX4_MAIN_MODE_OFFBOARD)

    def command_ack(self, command: int, result: int, target_system: int) -> bytes:
        return self.pack(mavlink.MAVLink_command_ack_message(command, result, 0, 0,
                                                             target_system, 0))

    def twin_heartbeat(self) -> bytes:
        return self.pack(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))

    def local_position(self, time_ms: int, pos_ned: np.ndarray, vel_ned: np.ndarray) -> bytes:
        return self.pack(mavlink.MAVLink_local_position_ned_message(
            int(time_ms) & 0xFFFFFFFF, *map(float, pos_ned), *map(float, vel_ned)))

    def velocity_setpoint(self, time_ms: int, target_system: int, vel_ned: np.ndarray) -> bytes:
        return self.pack(mavlink.MAVLink_set_position_target_local_ned_message(
            int(time_ms) & 0xFFFFFFFF, target_system, UAV_COMPONENT, mavlink.MAV_FRAME_LOCAL_NED,
            VELOCITY_ONLY, 0.0, 0.0, 0.0, *map(float, vel_ned), 0.0, 0.0, 0.0, 0.0, 0.0))

    def timesync(self, tc1: int, ts1: int) -> bytes:
        return self.pack(mavlink.MAVLink_timesync_message(int(tc1), int(ts1)))


def decode_datagram(data: bytes) -> tuple[list[mavlink.MAVLink_message], list[str]]:
    """The messages in one datagram, and a reason for every part that is not a valid message
    of the common dialect (bad prefix, bad CRC, unknown id, trailing bytes of a truncated one)."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    messages, errors = [], []
    try:
        parsed = parser.parse_buffer(bytes(data)) or []
    except Exception as error:  # pymavlink raises more than MAVError on hostile input
        return [], [f"{type(error).__name__}: {error}"]
    for message in parsed:
        if isinstance(message, mavlink.MAVLink_bad_data):
            errors.append(f"bad data: {message.reason}")
        elif isinstance(message, mavlink.MAVLink_unknown):
            errors.append(f"unknown message {message.get_type()}")
        else:
            messages.append(message)
    leftover = parser.buf_len()
    if leftover:
        errors.append(f"truncated: {leftover} trailing bytes")
    return messages, errors


def setpoint_problem(message: mavlink.MAVLink_set_position_target_local_ned_message,
                     system_id: int) -> str | None:
    """Why the fleet UAV `system_id` cannot follow this set-point (None: it can)."""
    if message.target_system != system_id:
        return f"target_system {message.target_system} is not {system_id}"
    if message.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
        return f"coordinate_frame {message.coordinate_frame} is not LOCAL_NED"
    if message.type_mask & IGNORE_VELOCITY or (message.type_mask & IGNORE_POSITION
                                                != IGNORE_POSITION):
        return f"type_mask {message.type_mask:#06x} is not a velocity set-point"
    velocity = np.array([message.vx, message.vy, message.vz])
    if not np.isfinite(velocity).all():
        return f"velocity {velocity.tolist()} is not finite"
    return None
