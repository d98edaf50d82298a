"""The node's health on /diagnostics (diagnostic_msgs/DiagnosticArray) and the no-data watchdog.

State, derived from what the node sees (the pipeline is not asked): `waiting for IMU` (no IMU sample yet),
`waiting for LiDAR` (IMU but no cloud), `initialising` (no filter state yet: static window or IMU
initialisation), `reset` (the pipeline reset since the last report or the last result says so), `degenerate`
(the last scan's information was degenerate), `tracking`. Levels: OK for tracking, WARN otherwise, and WARN
while a subscribed topic is silent. The values are every node and pipeline counter and, per pipeline stage,
the mean and max time (ms) over the last TIMING_LAST scans.
"""
from __future__ import annotations

from typing import Any, Dict, Iterable, List, Optional, Tuple

import numpy as np

TIMING_LAST = 100


def odometry_state(imu_received: int, clouds_received: int, has_state: bool, resets_now: int,
                   resets_reported: int, last_status: Optional[str], last_degenerate: bool) -> str:
    if imu_received == 0:
        return "waiting for IMU"
    if clouds_received == 0:
        return "waiting for LiDAR"
    if resets_now != resets_reported or last_status == "reset":
        return "reset"
    if not has_state:
        return "initialising"
    if last_degenerate:
        return "degenerate"
    return "tracking"


def timing_values(timings: Dict[str, Any]) -> List[Tuple[str, str]]:
    """(key, value) of the mean and max of the last TIMING_LAST times of each stage (deques of ms)."""
    out = []
    for stage, dq in timings.items():
        last = np.asarray(dq.copy(), dtype=float)[-TIMING_LAST:]  # deque.copy is atomic under the GIL
        if last.size:
            out.append((f"time_{stage}_mean_ms", f"{last.mean():.3f}"))
            out.append((f"time_{stage}_max_ms", f"{last.max():.3f}"))
    return out


def diagnostic_array(t_msg, name: str, hardware_id: str, state: str, silent: Iterable[str],
                     values: List[Tuple[str, str]]):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    silent = list(silent)
    st = DiagnosticStatus()
    st.name = name
    st.hardware_id = hardware_id
    ok = state == "tracking" and not silent
    st.level = DiagnosticStatus.OK if ok else DiagnosticStatus.WARN
    st.message = state + ("" if not silent else "; no data on " + ", ".join(silent))
    st.values = [KeyValue(key="state", value=state)] + [KeyValue(key=k, value=str(v)) for k, v in values]
    arr = DiagnosticArray()
    arr.header.stamp = t_msg
    arr.status = [st]
    return arr


def describe_publishers(infos) -> str:
    """'node (type, reliability/durability), ...' of rclpy TopicEndpointInfo, or 'none'."""
    out = []
    for i in infos:
        q = i.qos_profile
        ns = i.node_namespace.rstrip("/")
        out.append(f"{ns}/{i.node_name} ({i.topic_type}, {q.reliability.name.lower()}/{q.durability.name.lower()})")
    return ", ".join(out) if out else "none"


class Watchdog:
    """Per subscribed topic: the time of the last message; `silent(now)` lists topics quiet for `timeout` s
    (counted from the start until the first message), `to_warn(now)` those not yet warned about in this
    silence (a message re-arms the warning)."""

    def __init__(self, topics: Iterable[str], now: float):
        self.last = {t: None for t in topics}
        self.start = now
        self.warned = set()

    def seen(self, topic: str, now: float) -> None:
        self.last[topic] = now
        self.warned.discard(topic)

    def silent(self, now: float, timeout: float) -> List[str]:
        return [t for t, last in self.last.items() if now - (self.start if last is None else last) >= timeout]

    def to_warn(self, now: float, timeout: float) -> List[str]:
        out = [t for t in self.silent(now, timeout) if t not in self.warned]
        self.warned.update(out)
        return out
