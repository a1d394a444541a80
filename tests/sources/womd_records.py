"""WOMD ``Scenario`` records built in the tests with the package's schema (no dataset download)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from cbp_prio.sources.womd import write_records
from cbp_prio.sources.womd.schema import LaneType, SignalState, message_classes

CURRENT = 10  # WOMD: 1 s of history at 10 Hz before the current step


def make_scenario(scenario_id: str = "s0", num_steps: int = 91) -> Any:
    """A small ``Scenario``: SDC + vehicle + pedestrian + a track seen only in the future; 3 lanes; a signal.

    Track 0 (id 17, SDC) drives +x at 10 m/s from x=0 at the current step; track 1 (id 5, vehicle)
    drives +y at 4 m/s and is missing at 10 Hz step 2; track 2 (id 9, pedestrian) stands still;
    track 3 (id 30) appears only after the current step (not an agent). Lanes: 100 (surface
    street with boundaries), 101 (undefined type, no boundaries = intersection), 102 (bike lane,
    not read). Lane 100's signal is GO except STOP at the current step.
    """
    M = message_classes()
    sc = M["Scenario"](scenario_id=scenario_id, current_time_index=CURRENT, sdc_track_index=0)
    sc.timestamps_seconds.extend((np.arange(num_steps) * 0.1).tolist())
    t = (np.arange(num_steps) - CURRENT) * 0.1
    specs = [(17, 1, lambda k: (10.0 * t[k], 0.0, 0.0, 10.0, 0.0), (4.8, 2.1), lambda k: True),
             (5, 1, lambda k: (20.0, -30.0 + 4.0 * t[k], np.pi / 2, 0.0, 4.0), (4.5, 1.9), lambda k: k != 2),
             (9, 2, lambda k: (3.0, 8.0, 1.0, 0.0, 0.0), (0.6, 0.6), lambda k: True),
             (30, 1, lambda k: (50.0, 50.0, 0.0, 0.0, 0.0), (4.0, 2.0), lambda k: k > CURRENT + 5)]
    for tid, kind, pose, (length, width), ok in specs:
        track = sc.tracks.add(id=tid, object_type=kind)
        for k in range(num_steps):
            x, y, h, vx, vy = pose(k)
            track.states.add(center_x=x, center_y=y, heading=h, velocity_x=vx, velocity_y=vy,
                             length=length, width=width, valid=bool(ok(k)))
    lanes = [(100, LaneType.SURFACE_STREET, [(-20.0, 0.0), (40.0, 0.0)], True),
             (101, LaneType.UNDEFINED, [(20.0, -30.0), (20.0, 10.0)], False),
             (102, LaneType.BIKE_LANE, [(0.0, 3.0), (10.0, 3.0)], True)]
    for fid, kind, pts, bounded in lanes:
        feat = sc.map_features.add(id=fid)
        feat.lane.type = int(kind)
        for x, y in pts:
            feat.lane.polyline.add(x=x, y=y)
        if bounded:
            feat.lane.left_boundaries.add(boundary_feature_id=900)
            feat.lane.right_boundaries.add(boundary_feature_id=901)
    for k in range(num_steps):
        dyn = sc.dynamic_map_states.add()
        dyn.lane_states.add(lane=100, state=int(SignalState.STOP if k == CURRENT else SignalState.GO))
    sc.tracks_to_predict.add(track_index=1, difficulty=2)
    sc.tracks_to_predict.add(track_index=2, difficulty=1)
    sc.objects_of_interest.extend([17, 5])
    return sc


def write_womd(path: Path, scenarios: list[Any]) -> Path:
    """Serialise scenarios into one TFRecord file."""
    return write_records(path, [s.SerializeToString() for s in scenarios])


