"""Run one libsumo simulation and record every vehicle at 5 Hz, in windows of dense arrays.

SUMO runs at 0.1 s steps; every 2nd step (0.2 s, frame f at time f * 0.2 s) the subscribed values of
all vehicles are read (``vehicle.subscribe`` with position, angle, speed, lane and lane position: one
call per frame, no per-vehicle getters). Conversions happen here, at the source: heading
``radians(90 - angle)`` wrapped to [-pi, pi), and SUMO's front-bumper position shifted back by
length/2 along the heading to the vehicle centre. Vehicles that teleport or collide are marked
``dropped``. Only one libsumo simulation can run per process.

Shapes: T frames of a window, V vehicles seen so far in the simulation, N lanes of the network.
"""

from __future__ import annotations

from collections.abc import Generator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt
from cbp_prio.config import TrafficLightState
from cbp_prio.geometry import wrap_angle
from cbp_prio.sources.sumo.network_map import NetworkMap
from cbp_prio.sources.sumo.networks import sumo_binary

SUMO_STEP_S: Final = 0.1
STEPS_PER_FRAME: Final = 2
FRAME_S: Final = SUMO_STEP_S * STEPS_PER_FRAME

# rank used to combine the states of several links leaving one lane: the most permissive wins
_RANK_TO_STATE: Final = np.asarray(
    [TrafficLightState.NONE, TrafficLightState.RED, TrafficLightState.YELLOW, TrafficLightState.GREEN],
    dtype=np.int64,
)


def _char_rank_table() -> NDArrayInt:
    lut = np.zeros(256, dtype=np.int64)  # unknown / 'o' / 'O' (off): NONE
    for ch in "Gg":
        lut[ord(ch)] = 3
    for ch in "yY":
        lut[ord(ch)] = 2
    for ch in "rRsu":  # red, red, stop-then-go (treated as stop), red-yellow (still red)
        lut[ord(ch)] = 1
    return lut


_CHAR_RANK: Final = _char_rank_table()


@dataclass(frozen=True, eq=False)
class TrackWindow:
    """Dense 5 Hz tracks of all vehicles over a range of frames.

    Attributes:
        frame0: absolute frame number of row 0.
        veh_ids: (V,) int64 SUMO vehicle ids as numbers (randomTrips ids are integers).
        xy: (T, V, 2) float64 vehicle centre [m] (NaN where absent).
        heading: (T, V) float64 heading [rad], counter-clockwise from +x.
        speed: (T, V) float64 speed [m/s].
        lane: (T, V) int64 lane number (`NetworkMap`), -1 where absent or unknown.
        lane_pos: (T, V) float64 distance of the front bumper from the lane start [m].
        present: (T, V) bool vehicle is in the network.
        length_m: (V,) float64 vehicle lengths.
        width_m: (V,) float64 vehicle widths.
        dropped: (V,) bool vehicle teleported or collided (never used).
        tl_state: mapping absolute frame -> (N,) int64 `TrafficLightState` per lane at that frame
            (recorded at the cut frames only).
        lane_has_tl: (N,) bool lane is controlled by a traffic light.
    """

    frame0: int
    veh_ids: NDArrayInt
    xy: NDArrayFloat
    heading: NDArrayFloat
    speed: NDArrayFloat
    lane: NDArrayInt
    lane_pos: NDArrayFloat
    present: NDArrayBool
    length_m: NDArrayFloat
    width_m: NDArrayFloat
    dropped: NDArrayBool
    tl_state: dict[int, NDArrayInt]
    lane_has_tl: NDArrayBool


def sumo_command(net_file: Path, route_file: Path, add_file: Path, seed: int, end_s: float) -> list[str]:
    """The SUMO command line of a generation run.

    Args:
        net_file: ``.net.xml``.
        route_file: trips file.
        add_file: additional file with the vType distribution.
        seed: SUMO ``--seed``.
        end_s: simulation end [s].

    Returns:
        Arguments for ``libsumo.start``.
    """
    return [
        sumo_binary("sumo"), "-n", str(net_file), "-r", str(route_file), "-a", str(add_file),
        "--seed", str(seed % (2**31 - 1)), "--step-length", f"{SUMO_STEP_S}",
        "--lanechange.duration", "2", "--collision.action", "warn", "--collision.check-junctions", "false",
        "--time-to-teleport", "60", "--ignore-route-errors", "true", "--no-step-log", "true",
        "--no-warnings", "true", "--end", f"{end_s:.1f}", "--max-depart-delay", "20",
        "--default.speeddev", "0", "--threads", "1",
    ]


def centre_and_heading(
    front_xy: NDArrayFloat, angle_deg: NDArrayFloat, length_m: NDArrayFloat
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """SUMO's front-bumper position and compass angle -> vehicle centre and heading (the one conversion).

    Element-wise, so a value does not depend on the shape of the arrays it comes in (the
    counterfactual branches rely on this to reproduce the recorded future bit for bit).

    Args:
        front_xy: (..., 2) float64 front-bumper position [m].
        angle_deg: (...) float64 SUMO angle [deg], clockwise from north.
        length_m: (...) float64 vehicle length [m] (broadcast against ``angle_deg``).

    Returns:
        (centre (..., 2) [m], heading (...) [rad] in [-pi, pi), counter-clockwise from +x).
    """
    heading = wrap_angle(np.radians(90.0 - angle_deg))
    cos_h, sin_h = np.cos(heading), np.sin(heading)
    xy = np.stack([front_xy[..., 0] - 0.5 * length_m * cos_h, front_xy[..., 1] - 0.5 * length_m * sin_h], axis=-1)
    return xy, heading


class _TlTable:
    """Traffic-light links of a network as flat arrays, to turn state strings into lane states."""

    def __init__(self, traci: Any, lookup: dict[str, int], num_lanes: int) -> None:
        self.tls: list[str] = list(traci.trafficlight.getIDList())
        positions: list[int] = []
        lanes: list[int] = []
        offset = 0
        self.lengths: list[int] = []
        for tl in self.tls:
            links = traci.trafficlight.getControlledLinks(tl)
            for k, link_list in enumerate(links):
                for link in link_list:
                    for lane_id in (link[0], link[2]):
                        n = lookup.get(lane_id, -1)
                        if n >= 0:
                            positions.append(offset + k)
                            lanes.append(n)
            state_len = len(traci.trafficlight.getRedYellowGreenState(tl))
            self.lengths.append(state_len)
            offset += state_len
        self.positions = np.asarray(positions, dtype=np.int64)
        self.lanes = np.asarray(lanes, dtype=np.int64)
        self.num_lanes = num_lanes
        self.lane_has_tl = np.zeros(num_lanes, dtype=bool)
        self.lane_has_tl[self.lanes] = True

    def lane_states(self, traci: Any) -> NDArrayInt:
        rank = np.zeros(self.num_lanes, dtype=np.int64)
        if not self.tls:
            return _RANK_TO_STATE[rank]
        states = "".join(traci.trafficlight.getRedYellowGreenState(tl) for tl in self.tls)
        chars = np.frombuffer(states.encode("ascii", "replace"), dtype=np.uint8)
        ok = self.positions < chars.shape[0]
        np.maximum.at(rank, self.lanes[ok], _CHAR_RANK[chars[self.positions[ok]]])
        return _RANK_TO_STATE[rank]


def simulate_windows(
    cmd: Sequence[str],
    net_map: NetworkMap,
    cut_frames: Sequence[int],
    history_frames: int,
    future_frames: int,
    cuts_per_window: int = 10,
) -> Generator[tuple[list[int], TrackWindow], None, None]:
    """Run a simulation, yielding windows of tracks around groups of cut frames.

    The caller stops the simulation by closing the iterator (or breaking out of the loop).

    Args:
        cmd: SUMO command line (`sumo_command`).
        net_map: the network's lane tables.
        cut_frames: increasing absolute frames at which scenes will be cut.
        history_frames: frames before a cut needed (H - 1).
        future_frames: frames after a cut needed (F).
        cuts_per_window: cut frames per yielded window.

    Yields:
        (cut frames of this window, window spanning [first cut - history, last cut + future]).
    """
    import libsumo as traci
    from libsumo import constants as tc

    lookup = net_map.lane_lookup()
    num_lanes = int(net_map.lane_ids.shape[0])
    var_list = [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_LANE_ID, tc.VAR_LANEPOSITION]
    pos_v, ang_v, spd_v, lane_v, lpos_v = var_list
    traci.start(list(cmd))
    try:
        tl_table = _TlTable(traci, lookup, num_lanes)
        num_of: dict[str, int] = {}
        veh_ids: list[int] = []
        lengths: list[float] = []
        widths: list[float] = []
        type_size: dict[str, tuple[float, float]] = {}
        dropped: set[int] = set()
        frames: dict[int, tuple[NDArrayInt, NDArrayFloat, NDArrayInt]] = {}
        tl_states: dict[int, NDArrayInt] = {}
        cut_set = set(cut_frames)
        groups = [
            list(cut_frames[i : i + cuts_per_window]) for i in range(0, len(cut_frames), cuts_per_window)
        ]
        step = 0
        for gi, group in enumerate(groups):
            start, stop = group[0] - history_frames, group[-1] + future_frames
            while step < stop * STEPS_PER_FRAME:
                traci.simulationStep()
                step += 1
                for vid in traci.simulation.getDepartedIDList():
                    num_of[vid] = len(veh_ids)
                    veh_ids.append(int(vid) if vid.isdigit() else 10**9 + len(veh_ids))
                    tid = traci.vehicle.getTypeID(vid)
                    if tid not in type_size:
                        type_size[tid] = (traci.vehicletype.getLength(tid), traci.vehicletype.getWidth(tid))
                    size = type_size[tid]
                    lengths.append(size[0])
                    widths.append(size[1])
                    traci.vehicle.subscribe(vid, var_list)
                for vid in traci.simulation.getStartingTeleportIDList():
                    dropped.add(num_of[vid])
                for vid in traci.simulation.getCollidingVehiclesIDList():
                    if vid in num_of:
                        dropped.add(num_of[vid])
                if step % STEPS_PER_FRAME:
                    continue
                frame = step // STEPS_PER_FRAME
                res = traci.vehicle.getAllSubscriptionResults()
                nums = np.fromiter((num_of[v] for v in res), dtype=np.int64, count=len(res))
                vals = np.asarray(
                    [(r[pos_v][0], r[pos_v][1], r[ang_v], r[spd_v], r[lpos_v]) for r in res.values()],
                    dtype=np.float64,
                ).reshape(-1, 5)
                lanes = np.fromiter((lookup.get(r[lane_v], -1) for r in res.values()), dtype=np.int64,
                                    count=len(res))
                frames[frame] = (nums, vals, lanes)
                if frame in cut_set:
                    tl_states[frame] = tl_table.lane_states(traci)
            window = _dense(frames, start, stop, veh_ids, lengths, widths, dropped, tl_states, tl_table)
            yield group, window
            keep_from = groups[gi + 1][0] - history_frames if gi + 1 < len(groups) else stop + 1
            for f in [f for f in frames if f < keep_from]:
                del frames[f]
            for f in [f for f in tl_states if f < keep_from]:
                del tl_states[f]
    finally:
        traci.close()


def _dense(
    frames: dict[int, tuple[NDArrayInt, NDArrayFloat, NDArrayInt]],
    start: int,
    stop: int,
    veh_ids: list[int],
    lengths: list[float],
    widths: list[float],
    dropped: set[int],
    tl_states: dict[int, NDArrayInt],
    tl_table: _TlTable,
) -> TrackWindow:
    num_t, num_v = stop - start + 1, len(veh_ids)
    raw = np.full((num_t, num_v, 4), np.nan)
    lane = np.full((num_t, num_v), -1, dtype=np.int64)
    present = np.zeros((num_t, num_v), dtype=bool)
    for f in range(start, stop + 1):
        if f not in frames:
            continue
        nums, vals, lanes = frames[f]
        t = f - start
        raw[t, nums] = vals[:, [0, 1, 2, 3]]
        present[t, nums] = True
        lane[t, nums] = lanes
    lane_pos = np.full((num_t, num_v), np.nan)
    for f in range(start, stop + 1):
        if f in frames:
            lane_pos[f - start, frames[f][0]] = frames[f][1][:, 4]
    length = np.asarray(lengths, dtype=np.float64)
    xy, heading = centre_and_heading(raw[..., :2], raw[..., 2], length)
    drop = np.zeros(num_v, dtype=bool)
    if dropped:
        drop[list(dropped)] = True
    return TrackWindow(
        frame0=start,
        veh_ids=np.asarray(veh_ids, dtype=np.int64),
        xy=xy,
        heading=heading,
        speed=raw[..., 3],
        lane=lane,
        lane_pos=lane_pos,
        present=present,
        length_m=length,
        width_m=np.asarray(widths, dtype=np.float64),
        dropped=drop,
        tl_state={f: s for f, s in tl_states.items() if start <= f <= stop},
        lane_has_tl=tl_table.lane_has_tl,
    )
