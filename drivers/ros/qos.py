"""Named QoS profiles of the node and the simulated robots (no bare depths elsewhere).

Practice measured on these machines with Fast DDS (shared/reference/ros-interfaces.md):
RELIABLE + VOLATILE + KEEP_LAST 1 matches every subscriber of the robots' command topics, and a
best-effort publisher can never reach a reliable subscription, so commands are never
best-effort.
"""

from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

from drivers.ros.config import QosConfig


def command_profile(cfg: QosConfig) -> QoSProfile:
    """The QoS of robot command topics, from the profile's ``[qos]`` table."""
    return QoSProfile(
        reliability=ReliabilityPolicy[cfg.reliability.upper()],
        durability=DurabilityPolicy[cfg.durability.upper()],
        history=HistoryPolicy.KEEP_LAST,
        depth=cfg.depth,
    )


# Commands to the robots: only the newest command matters (a new trajectory replaces the running
# one; a twist supersedes the last), so depth 1; reliable so a stop is never dropped; volatile so
# a late-joining controller never executes an old command.
COMMANDS = command_profile(QosConfig())

# /io_and_status_controller/robot_program_running is latched by the UR driver: a subscriber that
# joins later must still learn whether the program runs, so transient local on both sides.
ROBOT_STATUS_LATCHED = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
)

# /joint_states, odometry: high-rate state where the newest sample wins. A best-effort
# subscription matches both reliable and best-effort publishers.
SENSOR_DATA: QoSProfile = qos_profile_sensor_data

# /joint_states read on demand: the reader holds only the newest few samples, and a read takes
# them all and keeps the newest of the arm's. Not depth 1: JointState has no key, so another
# robot publishing on the topic (a gripper's own broadcaster) would push the arm's only sample
# out; 4 leaves room for such a publisher interleaving. Best effort matches both reliable and
# best-effort publishers.
LATEST_STATE = QoSProfile(
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=4,
)

# Publishers of high-rate state in the simulators (the real joint_state_broadcaster is reliable
# with the default depth of 10).
STATE_PUBLISHER = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
)

# Gesture events and diagnostics: for people and loggers; keep a short backlog so a slow
# subscriber sees bursts, reliable so a recording is complete.
EVENTS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
)
