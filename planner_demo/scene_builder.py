"""Scenes from the closed loop: a ring buffer of the last H states of every vehicle (at 5 Hz).

SUMO reports the front-bumper position and a compass angle; `AgentSnapshot` holds vehicle centres and
headings in the world frame (converted once, where the values are read).

Shapes: n vehicles in a snapshot, A agents in the scene, H history steps, L lane pieces, P points.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from cbp_prio.array_types import NDArrayFloat, NDArrayInt
from cbp_prio.config import TrafficLightState
from cbp_prio.geometry import wrap_angle
from cbp_prio.scene import Scene
from cbp_prio.sources.sumo.network_map import NetworkMap


def sumo_heading(angle_deg: float) -> float:
    """SUMO angle (degrees clockwise from north) to heading (radians counter-clockwise from +x).

    Args:
        angle_deg: SUMO angle.

    Returns:
        Heading [rad] in [-pi, pi).
    """
    return wrap_angle(math.radians(90.0 - angle_deg))


def sumo_angle(heading_rad: float) -> float:
    """Heading (radians counter-clockwise from +x) to SUMO angle (degrees clockwise from north).

    Args:
        heading_rad: heading.

    Returns:
        SUMO angle in [0, 360).
    """
    return float((90.0 - np.degrees(heading_rad)) % 360.0)


@dataclass(frozen=True, eq=False)
class AgentSnapshot:
    """States of all vehicles at one time.

    Attributes:
        time_s: simulation time.
        ids: SUMO vehicle ids, in row order.
        xy: (n, 2) centres [m].
        heading: (n,) headings [rad].
        velocity: (n, 2) velocities [m/s].
        size_lw: (n, 2) length and width [m].
    """

    time_s: float
    ids: tuple[str, ...]
    xy: NDArrayFloat
    heading: NDArrayFloat
    velocity: NDArrayFloat
    size_lw: NDArrayFloat

    def row(self) -> dict[str, int]:
        """Map of id to row.

        Returns:
            The dict.
        """
        return {vid: i for i, vid in enumerate(self.ids)}


class HistoryBuffer:
    """The last ``history_steps`` snapshots, and the scene they make.

    Args:
        history_steps: H.
        dt_s: spacing of the snapshots.
    """

    def __init__(self, history_steps: int, dt_s: float) -> None:
        self.history_steps = history_steps
        self.dt_s = dt_s
        self._buf: deque[AgentSnapshot] = deque(maxlen=history_steps)
        self._rows: deque[dict[str, int]] = deque(maxlen=history_steps)
        self.int_ids: dict[str, int] = {}

    def push(self, snap: AgentSnapshot) -> None:
        """Append a snapshot (the oldest one drops out).

        Args:
            snap: the snapshot.
        """
        self._buf.append(snap)
        self._rows.append(snap.row())

    @property
    def latest(self) -> AgentSnapshot:
        """The newest snapshot."""
        return self._buf[-1]

    def int_id(self, vid: str) -> int:
        """Stable integer id of a SUMO id (the first id seen gets 0).

        Args:
            vid: SUMO id.

        Returns:
            The integer id.
        """
        if vid not in self.int_ids:
            self.int_ids[vid] = len(self.int_ids)
        return self.int_ids[vid]

    def build_scene(
        self,
        ego_id: str,
        radius_m: float,
        network_map: NetworkMap,
        lane_radius_m: float,
        lane_tl: dict[str, int] | None = None,
    ) -> tuple[Scene, list[str]]:
        """The scene around the ego from the buffered snapshots.

        Args:
            ego_id: SUMO id of the ego (must be in the latest snapshot).
            radius_m: vehicles within this distance of the ego (now) are agents.
            network_map: lane pieces of the network.
            lane_radius_m: lane pieces with a point within this distance are kept.
            lane_tl: traffic-light state (`TrafficLightState`) per SUMO lane id.

        Returns:
            The scene and the SUMO ids of its agents (row order; the ego first).
        """
        cur = self.latest
        rows = self._rows[-1]
        ego_xy = cur.xy[rows[ego_id]]
        d = np.linalg.norm(cur.xy - ego_xy, axis=1)
        others = [vid for vid, dist in zip(cur.ids, d, strict=True) if vid != ego_id and dist <= radius_m]
        agent_ids = [ego_id, *sorted(others, key=lambda v: float(d[rows[v]]))]
        A, H = len(agent_ids), self.history_steps
        xy = np.zeros((A, H, 2))
        heading = np.zeros((A, H))
        vel = np.zeros((A, H, 2))
        valid = np.zeros((A, H), dtype=bool)
        offset = H - len(self._buf)
        for h, (snap, r) in enumerate(zip(self._buf, self._rows, strict=True)):
            for a, vid in enumerate(agent_ids):
                i = r.get(vid)
                if i is None:
                    continue
                xy[a, offset + h] = snap.xy[i]
                heading[a, offset + h] = snap.heading[i]
                vel[a, offset + h] = snap.velocity[i]
                valid[a, offset + h] = True
        size = np.stack([cur.size_lw[rows[v]] for v in agent_ids])
        pieces = network_map.piece_xy
        near = (np.linalg.norm(pieces - ego_xy, axis=-1) <= lane_radius_m).any(axis=1)
        lane_xy = pieces[near].astype(np.float64)
        piece_lane = network_map.piece_lane[near]
        tl_state: NDArrayInt | None = None
        if lane_tl is not None:
            names = network_map.lane_ids[piece_lane]
            tl_state = np.array([lane_tl.get(str(n), int(TrafficLightState.NONE)) for n in names], dtype=np.int64)
        scene = Scene(
            ids=np.array([self.int_id(v) for v in agent_ids], dtype=np.int64),
            types=np.ones(A, dtype=np.int64),
            history_xy=xy,
            history_heading=heading,
            history_velocity=vel,
            history_valid=valid,
            size_lw=size.astype(np.float64),
            ego_index=0,
            lane_xy=lane_xy,
            lane_valid=np.ones(lane_xy.shape[:2], dtype=bool),
            dt_s=self.dt_s,
            lane_tl_state=tl_state,
            lane_is_intersection=network_map.lane_is_internal[piece_lane].astype(bool),
            id_names=np.asarray(agent_ids, dtype=np.str_),
        )
        return scene, agent_ids
