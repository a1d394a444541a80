"""Cut ego-centred `Scene`s out of recorded SUMO tracks, and flag the interactions they contain.

At a cut frame c (5 Hz), a scene holds H = 6 history states (frames c-5 .. c, the last is current)
and F = 40 future states (c+1 .. c+40): 1 s + 8 s at dt 0.2 s. The ego is a random vehicle present
over the whole window (and moving at some point); several egos are cut per frame, at least
``ego_separation_m`` apart. Agents are the vehicles present at the current frame within
``radius_m`` of the ego (nearest ``max_agents``, ego first). Lanes are the network's lane pieces
with a point within ``radius_m`` of the ego, with their traffic-light state at the current frame.

Interaction flags (computed over the scene's 46 frames, on the scene's agents only):

- ``leader_follower``: at some frame (checked every 1 s), two vehicles are on the same normal lane,
  the follower at most 20 m behind the leader (front-bumper distance), both faster than 2 m/s with
  speeds within 2 m/s of each other (the follower tracks the leader), and one of the two is within
  30 m of the ego at the current time (or is the ego).
- ``yielding``: a vehicle within 50 m of the ego (at the current time) is slower than 1 m/s at most
  20 m before the end of a normal lane that has no traffic light, having driven faster than 3 m/s
  earlier in the window (it decelerated to a near-stop), while another vehicle moves (> 1 m/s) on an
  internal lane of the junction it approaches.
- ``lane_change``: a vehicle within 30 m of the ego (at the current time) moves between two lanes of
  the same edge between consecutive frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from cbp_prio.config import DT_S, FUTURE_STEPS, HISTORY_STEPS, AgentType, TrafficLightState
from cbp_prio.scene import Scene
from cbp_prio.sources.sumo.network_map import NetworkMap
from cbp_prio.sources.sumo.simulate import TrackWindow

INTERACTION_KINDS: Final = ("leader_follower", "yielding", "lane_change")


@dataclass(frozen=True)
class CutConfig:
    """How scenes are cut from tracks.

    Attributes:
        history_steps: H, states including the current one.
        future_steps: F.
        dt_s: scene time step [s] (the 5 Hz recording rate).
        radius_m: agents and lanes within this distance of the ego are kept.
        max_agents: cap on agents per scene (nearest kept, ego included).
        egos_per_cut: at most this many egos per cut frame.
        ego_separation_m: egos of one cut frame are at least this far apart.
        min_ego_speed_mps: the ego exceeds this speed at some frame of the window.
    """

    history_steps: int = HISTORY_STEPS
    future_steps: int = FUTURE_STEPS
    dt_s: float = DT_S
    radius_m: float = 100.0
    max_agents: int = 64
    egos_per_cut: int = 16
    ego_separation_m: float = 25.0
    min_ego_speed_mps: float = 1.0


@dataclass(frozen=True)
class SceneStats:
    """Summary of one cut scene.

    Attributes:
        num_agents: A.
        leader_follower: scene has a close leader-follower pair near the ego.
        yielding: scene has a yielding event at a junction near the ego.
        lane_change: scene has a lane change near the ego.
        cut_frame: absolute 5 Hz frame of the scene's current time (SUMO step ``2 * cut_frame``).
    """

    num_agents: int
    leader_follower: bool
    yielding: bool
    lane_change: bool
    cut_frame: int = -1


def cut_scenes(
    window: TrackWindow,
    net_map: NetworkMap,
    cut_frames: list[int],
    rng: np.random.Generator,
    cfg: CutConfig,
) -> list[tuple[Scene, SceneStats]]:
    """Cut scenes at the given frames of a window.

    Args:
        window: dense tracks covering [cut - (H-1), cut + F] for every cut frame.
        net_map: lane tables of the network.
        cut_frames: absolute frames to cut at.
        rng: generator (ego choice).
        cfg: cutting parameters.

    Returns:
        (scene, stats) pairs in a deterministic order.
    """
    out: list[tuple[Scene, SceneStats]] = []
    usable = ~window.dropped
    h, f = cfg.history_steps, cfg.future_steps
    for c in cut_frames:
        r = c - window.frame0
        rows = slice(r - h + 1, r + f + 1)
        pres = window.present[rows]
        speed = np.where(pres, window.speed[rows], 0.0)
        cand = np.flatnonzero(pres.all(axis=0) & usable & (speed.max(axis=0) > cfg.min_ego_speed_mps))
        if cand.size == 0:
            continue
        cur_xy = window.xy[r]
        chosen: list[int] = []
        for v in rng.permutation(cand).tolist():
            if chosen:
                d = np.linalg.norm(cur_xy[chosen] - cur_xy[v], axis=1)
                if (d < cfg.ego_separation_m).any():
                    continue
            chosen.append(v)
            if len(chosen) >= cfg.egos_per_cut:
                break
        now_idx = np.flatnonzero(window.present[r] & usable)
        tl = window.tl_state.get(c)
        for ego in chosen:
            out.append(_one_scene(window, net_map, r, rows, ego, now_idx, tl, cfg))
    return out


def _one_scene(
    w: TrackWindow,
    nm: NetworkMap,
    r: int,
    rows: slice,
    ego: int,
    now_idx: np.ndarray,
    tl: np.ndarray | None,
    cfg: CutConfig,
) -> tuple[Scene, SceneStats]:
    h = cfg.history_steps
    ego_xy = w.xy[r, ego]
    d = np.linalg.norm(w.xy[r, now_idx] - ego_xy, axis=1)
    keep = d <= cfg.radius_m
    idx, dist = now_idx[keep], d[keep]
    order = np.argsort(dist, kind="stable")
    agents = idx[order]
    agents = np.concatenate([[ego], agents[agents != ego]])[: cfg.max_agents]
    dist_now = np.linalg.norm(w.xy[r, agents] - ego_xy, axis=1)

    pres = w.present[rows][:, agents].T  # (A, H+F)
    xy = np.where(pres[..., None], w.xy[rows][:, agents].transpose(1, 0, 2), 0.0)
    heading = np.where(pres, w.heading[rows][:, agents].T, 0.0)
    speed = np.where(pres, w.speed[rows][:, agents].T, 0.0)
    vel = speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)

    piece_d2 = ((nm.piece_xy - ego_xy.astype(np.float32)) ** 2).sum(axis=-1).min(axis=-1)
    pieces = np.flatnonzero(piece_d2 <= cfg.radius_m**2)
    piece_lane = nm.piece_lane[pieces]
    lane_xy = nm.piece_xy[pieces]
    if tl is None:
        tl_state = np.full(pieces.shape[0], int(TrafficLightState.NONE), dtype=np.int64)
    else:
        tl_state = tl[piece_lane].astype(np.int64)

    scene = Scene(
        ids=w.veh_ids[agents].astype(np.int64),
        types=np.full(agents.shape[0], int(AgentType.VEHICLE), dtype=np.int64),
        history_xy=xy[:, :h].astype(np.float32),
        history_heading=heading[:, :h].astype(np.float32),
        history_velocity=vel[:, :h].astype(np.float32),
        history_valid=pres[:, :h].copy(),
        size_lw=np.stack([w.length_m[agents], w.width_m[agents]], axis=-1).astype(np.float32),
        ego_index=0,
        lane_xy=lane_xy.astype(np.float32),
        lane_valid=np.ones(lane_xy.shape[:2], dtype=bool),
        dt_s=float(cfg.dt_s),
        future_xy=xy[:, h:].astype(np.float32),
        future_valid=pres[:, h:].copy(),
        lane_tl_state=tl_state,
        lane_is_intersection=nm.lane_is_internal[piece_lane].copy(),
    )
    lane = np.where(pres, w.lane[rows][:, agents].T, -1)
    lane_pos = np.where(pres, w.lane_pos[rows][:, agents].T, 0.0)
    stats = SceneStats(
        num_agents=int(agents.shape[0]),
        leader_follower=_leader_follower(lane, lane_pos, speed, nm, dist_now <= 30.0),
        yielding=_yielding(lane, lane_pos, speed, nm, w.lane_has_tl, dist_now <= 50.0),
        lane_change=_lane_change(lane, nm, dist_now <= 30.0),
        cut_frame=int(w.frame0 + r),
    )
    return scene, stats


def _leader_follower(lane: np.ndarray, pos: np.ndarray, speed: np.ndarray, nm: NetworkMap,
                     near: np.ndarray) -> bool:
    """lane, pos, speed: (A, T) with lane -1 where absent; near: (A,)."""
    for t in range(0, lane.shape[1], 5):
        ln = lane[:, t]
        ok = (ln >= 0) & (speed[:, t] > 2.0)
        ok[ok] &= ~nm.lane_is_internal[ln[ok]]
        i = np.flatnonzero(ok)
        if i.size < 2:
            continue
        same = ln[i][:, None] == ln[i][None, :]
        gap = pos[i, t][None, :] - pos[i, t][:, None]  # [a, b]: b ahead of a
        dv = np.abs(speed[i, t][None, :] - speed[i, t][:, None])
        pair_near = near[i][:, None] | near[i][None, :]
        if (same & (gap > 0) & (gap <= 20.0) & (dv < 2.0) & pair_near).any():
            return True
    return False


def _yielding(lane: np.ndarray, pos: np.ndarray, speed: np.ndarray, nm: NetworkMap,
              lane_has_tl: np.ndarray, near: np.ndarray) -> bool:
    ran_fast = np.maximum.accumulate(speed, axis=1) > 3.0
    for t in range(lane.shape[1]):
        ln = lane[:, t]
        present = ln >= 0
        if not present.any():
            continue
        safe_ln = np.where(present, ln, 0)
        internal = nm.lane_is_internal[safe_ln] & present
        passing = internal & (speed[:, t] > 1.0)
        if not passing.any():
            continue
        to_end = nm.lane_length_m[safe_ln] - pos[:, t]
        stopped = (present & ~internal & near & ran_fast[:, t] & (speed[:, t] < 1.0) & (to_end <= 20.0)
                   & ~lane_has_tl[safe_ln])
        if not stopped.any():
            continue
        if np.isin(nm.lane_junction[safe_ln[stopped]], nm.lane_junction[safe_ln[passing]]).any():
            return True
    return False


def _lane_change(lane: np.ndarray, nm: NetworkMap, near: np.ndarray) -> bool:
    a, b = lane[near, :-1], lane[near, 1:]
    both = (a >= 0) & (b >= 0) & (a != b)
    if not both.any():
        return False
    la, lb = a[both], b[both]
    normal = ~nm.lane_is_internal[la] & ~nm.lane_is_internal[lb]
    return bool((normal & (nm.lane_edge[la] == nm.lane_edge[lb])).any())
