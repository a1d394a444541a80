"""The lane graph around the ego, read once per network with sumolib.

`LaneGraph` answers the questions the candidate generator asks: which lane the ego is on (position
and heading), its left and right neighbours, and the lane sequence ahead (through junction-internal
lanes) that follows the ego's route. Lane shapes and the resampled lane pieces come from
``cbp_prio.sources.sumo.network_map`` (the scene generator's lane extraction), so the planner, the
scenes and the model see the same map.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cbp_prio.array_types import NDArrayFloat
from cbp_prio.sources.sumo.network_map import NetworkMap, load_network_map


@dataclass(frozen=True, eq=False)
class LaneInfo:
    """One SUMO lane.

    Attributes:
        lane_id: SUMO lane id.
        edge_id: SUMO edge id (internal edges start with ':').
        index: lane index within its edge (0 = rightmost).
        shape_xy: (M, 2) centreline [m].
        arc_m: (M,) arc length at each shape point [m].
        speed_mps: speed limit.
        internal: the lane lies inside a junction.
        successors: lanes reachable next (internal lanes included, in connection order).
        left_id: the lane to the left on the same edge, or None.
        right_id: the lane to the right on the same edge, or None.
        ends_at_junction: a normal lane whose successors are junction-internal lanes.
    """

    lane_id: str
    edge_id: str
    index: int
    shape_xy: NDArrayFloat
    arc_m: NDArrayFloat
    speed_mps: float
    internal: bool
    successors: tuple[str, ...]
    left_id: str | None
    right_id: str | None
    ends_at_junction: bool

    @property
    def length_m(self) -> float:
        """Centreline length [m]."""
        return float(self.arc_m[-1])


@dataclass(frozen=True, eq=False)
class LanePath:
    """A lane sequence ahead of a point, as one polyline.

    Attributes:
        xy: (M, 2) polyline [m], starting at the projection of the query point.
        arc_m: (M,) arc length [m], from 0.
        lane_ids: the lanes followed, in order.
        on_route: every normal lane of the sequence lies on the route (when a route was given).
        junction_entry_m: arc lengths where the path enters a junction (normal lane end).
        dead_end_m: arc length where the lane graph ends (no successor), or inf.
        speed_limit_mps: the smallest speed limit along the first 100 m.
        lane_end_m: arc length where each lane of ``lane_ids`` ends.
    """

    xy: NDArrayFloat
    arc_m: NDArrayFloat
    lane_ids: tuple[str, ...]
    on_route: bool
    junction_entry_m: tuple[float, ...]
    dead_end_m: float
    speed_limit_mps: float
    lane_end_m: tuple[float, ...]

    @property
    def length_m(self) -> float:
        """Path length [m]."""
        return float(self.arc_m[-1])

    def end_of_lane_m(self, lane_id: str) -> float | None:
        """Arc length where a lane of the sequence ends.

        Args:
            lane_id: SUMO lane id.

        Returns:
            The arc length [m], or None when the path does not follow that lane.
        """
        if lane_id not in self.lane_ids:
            return None
        return self.lane_end_m[self.lane_ids.index(lane_id)]


def _arc(xy: NDArrayFloat) -> NDArrayFloat:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])


def project_on_polyline(xy: NDArrayFloat, arc: NDArrayFloat, point: NDArrayFloat) -> tuple[float, float]:
    """Arc length and signed lateral offset (left positive) of a point's projection on a polyline.

    Args:
        xy: (M, 2) polyline, M >= 2.
        arc: (M,) its arc length.
        point: (2,) the point.

    Returns:
        (s, offset) in metres.
    """
    a, b = xy[:-1], xy[1:]
    ab = b - a
    len2 = np.maximum((ab**2).sum(axis=1), 1e-12)
    t = np.clip(((point - a) * ab).sum(axis=1) / len2, 0.0, 1.0)
    proj = a + t[:, None] * ab
    d2 = ((point - proj) ** 2).sum(axis=1)
    i = int(np.argmin(d2))
    seg = ab[i] / np.sqrt(len2[i])
    rel = point - proj[i]
    offset = float(seg[0] * rel[1] - seg[1] * rel[0])
    return float(arc[i] + t[i] * np.sqrt(len2[i])), offset


def interp_polyline(xy: NDArrayFloat, arc: NDArrayFloat, s: NDArrayFloat) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Points and unit tangents at arc lengths, extrapolating straight beyond both ends.

    Args:
        xy: (M, 2) polyline.
        arc: (M,) arc length (increasing).
        s: (...) arc lengths.

    Returns:
        points (..., 2) and tangents (..., 2).
    """
    s = np.asarray(s, dtype=np.float64)
    seg = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(arc) - 2)
    d = xy[seg + 1] - xy[seg]
    seg_len = np.maximum(arc[seg + 1] - arc[seg], 1e-9)
    tan = d / seg_len[..., None]
    pts = xy[seg] + tan * (s - arc[seg])[..., None]
    return pts, tan


class LaneGraph:
    """Lanes of one SUMO network, their neighbours and successors.

    Args:
        net_file: the ``.net.xml``.
    """

    def __init__(self, net_file: Path) -> None:
        import sumolib

        self.net_file = Path(net_file)
        self.network_map: NetworkMap = load_network_map(self.net_file)
        net = sumolib.net.readNet(str(self.net_file), withInternal=True)
        lanes: dict[str, LaneInfo] = {}
        for edge in net.getEdges(withInternal=True):
            internal = edge.getFunction() == "internal"
            edge_lanes = edge.getLanes()
            for lane in edge_lanes:
                succ: list[str] = []
                for con in lane.getOutgoing():
                    via = con.getViaLaneID()
                    succ.append(via if via else con.getToLane().getID())
                shape = np.asarray(lane.getShape(), dtype=np.float64)[:, :2]
                if shape.shape[0] < 2:
                    shape = np.vstack([shape, shape + 1e-3])
                idx = int(lane.getIndex())
                lanes[lane.getID()] = LaneInfo(
                    lane_id=lane.getID(),
                    edge_id=edge.getID(),
                    index=idx,
                    shape_xy=shape,
                    arc_m=_arc(shape),
                    speed_mps=float(lane.getSpeed()),
                    internal=internal,
                    successors=tuple(succ),
                    left_id=edge_lanes[idx + 1].getID() if (idx + 1 < len(edge_lanes) and not internal) else None,
                    right_id=edge_lanes[idx - 1].getID() if (idx > 0 and not internal) else None,
                    ends_at_junction=(not internal) and any(s.startswith(":") for s in succ),
                )
        self.lanes = lanes
        self.edge_lanes: dict[str, list[str]] = {}
        for info in lanes.values():
            self.edge_lanes.setdefault(info.edge_id, []).append(info.lane_id)
        nm = self.network_map
        self._piece_xy = nm.piece_xy.astype(np.float64)
        d = np.diff(self._piece_xy, axis=1)
        self._piece_dir = np.arctan2(d[..., 1], d[..., 0])
        self._piece_lane_id = nm.lane_ids[nm.piece_lane]

    def lane(self, lane_id: str) -> LaneInfo:
        """Lane by id.

        Args:
            lane_id: SUMO lane id.

        Returns:
            Its `LaneInfo`.
        """
        return self.lanes[lane_id]

    def locate(
        self, xy: NDArrayFloat, heading_rad: float, route_edges: tuple[str, ...] = (), radius_m: float = 6.0
    ) -> str | None:
        """The lane a pose is on: near, aligned with the heading, on the route when possible.

        Args:
            xy: (2,) position [m].
            heading_rad: heading [rad].
            route_edges: the route; lanes of its edges are preferred.
            radius_m: lanes farther than this are not considered.

        Returns:
            A lane id, or None when no lane is near.
        """
        p = np.asarray(xy, dtype=np.float64)
        seg_a = self._piece_xy[:, :-1]
        seg_b = self._piece_xy[:, 1:]
        ab = seg_b - seg_a
        len2 = np.maximum((ab**2).sum(-1), 1e-12)
        t = np.clip(((p - seg_a) * ab).sum(-1) / len2, 0.0, 1.0)
        dist = np.linalg.norm(seg_a + t[..., None] * ab - p, axis=-1)
        dh = np.abs((self._piece_dir - heading_rad + np.pi) % (2 * np.pi) - np.pi)
        score = dist + 4.0 * dh
        score = np.where(dist <= radius_m, score, np.inf)
        best_per_piece = score.min(axis=1)
        if not np.isfinite(best_per_piece).any():
            return None
        route = set(route_edges)
        best: tuple[float, str] | None = None
        for i in np.argsort(best_per_piece)[:12]:
            if not np.isfinite(best_per_piece[i]):
                break
            lane_id = str(self._piece_lane_id[i])
            info = self.lanes.get(lane_id)
            if info is None:
                continue
            penalty = 0.0 if (not route or info.edge_id in route or info.internal) else 1.5
            val = float(best_per_piece[i]) + penalty
            if best is None or val < best[0]:
                best = (val, lane_id)
        return None if best is None else best[1]

    def _next_route_edge(self, edge_id: str, route_edges: tuple[str, ...]) -> str | None:
        if edge_id in route_edges:
            i = route_edges.index(edge_id)
            return route_edges[i + 1] if i + 1 < len(route_edges) else None
        return None

    def _leads_to(self, lane_id: str, edge_id: str, depth: int = 4) -> bool:
        """Whether following internal lanes from ``lane_id`` reaches ``edge_id``."""
        info = self.lanes[lane_id]
        if info.edge_id == edge_id:
            return True
        if not info.internal or depth == 0:
            return False
        return any(self._leads_to(s, edge_id, depth - 1) for s in info.successors if s in self.lanes)

    def _normal_after(self, lane_id: str, depth: int = 4) -> list[str]:
        """The normal lanes reached from a lane through internal lanes (itself when normal)."""
        info = self.lanes[lane_id]
        if not info.internal:
            return [lane_id]
        if depth == 0:
            return []
        out: list[str] = []
        for s in info.successors:
            if s in self.lanes:
                out += self._normal_after(s, depth - 1)
        return out

    def _route_depth(self, lane_id: str, route_edges: tuple[str, ...], depth: int) -> int:
        """How many further route edges can be reached from a lane along the route (up to ``depth``)."""
        if depth == 0:
            return 0
        best = 0
        for normal in self._normal_after(lane_id):
            edge = self.lanes[normal].edge_id
            nxt = self._next_route_edge(edge, route_edges)
            if nxt is None:
                continue
            for s in self.lanes[normal].successors:
                if s in self.lanes and self._leads_to(s, nxt):
                    best = max(best, 1 + self._route_depth(s, route_edges, depth - 1))
        return best

    def path_ahead(
        self, lane_id: str, start_xy: NDArrayFloat, route_edges: tuple[str, ...], length_m: float
    ) -> LanePath:
        """Follow the lane graph from a point, choosing successors that stay on the route.

        Args:
            lane_id: the lane to start on.
            start_xy: (2,) the point; the path starts at its projection on the lane.
            route_edges: route edge ids (successors leading to the next route edge are preferred).
            length_m: the path is followed at least this far (or until the graph ends).

        Returns:
            The path.
        """
        info = self.lanes[lane_id]
        s0, _ = project_on_polyline(info.shape_xy, info.arc_m, np.asarray(start_xy, dtype=np.float64))
        pts: list[NDArrayFloat] = []
        first, _ = interp_polyline(info.shape_xy, info.arc_m, np.asarray([s0]))
        pts.append(first)
        pts.append(info.shape_xy[info.arc_m > s0 + 1e-6])
        total = info.length_m - s0
        lane_ids = [lane_id]
        lane_ends = [total]
        on_route = (not route_edges) or info.edge_id in route_edges or info.internal
        junction_entry: list[float] = []
        speed_limit = info.speed_mps
        last_normal = info.edge_id if not info.internal else None
        dead_end = np.inf
        cur = info
        while total < length_m:
            if cur.ends_at_junction:
                junction_entry.append(total)
            succ = [s for s in cur.successors if s in self.lanes]
            if not succ:
                dead_end = total
                break
            nxt_edge = self._next_route_edge(last_normal, route_edges) if last_normal else None
            choice = None
            if nxt_edge is not None:
                good = [s for s in succ if self._leads_to(s, nxt_edge)]
                if good:
                    choice = max(good, key=lambda s: self._route_depth(s, route_edges, 3))
            if choice is None:
                if route_edges and last_normal in route_edges and nxt_edge is not None:
                    on_route = False
                choice = succ[0]
            cur = self.lanes[choice]
            if not cur.internal:
                route_done = bool(route_edges) and last_normal == route_edges[-1]
                last_normal = cur.edge_id
                if route_edges and cur.edge_id not in route_edges and not route_done:
                    on_route = False
                if route_done:
                    route_edges = ()
            lane_ids.append(choice)
            pts.append(cur.shape_xy)
            if total < 100.0:
                speed_limit = min(speed_limit, cur.speed_mps)
            total += cur.length_m
            lane_ends.append(total)
        xy = np.vstack([p for p in pts if len(p)])
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-3])
        xy = xy[keep]
        if xy.shape[0] < 2:
            xy = np.vstack([xy, xy[-1:] + 1e-2])
        arc = _arc(xy)
        return LanePath(
            xy=xy,
            arc_m=arc,
            lane_ids=tuple(lane_ids),
            on_route=bool(on_route),
            junction_entry_m=tuple(junction_entry),
            dead_end_m=float(min(dead_end, arc[-1])) if np.isfinite(dead_end) else float("inf"),
            speed_limit_mps=float(speed_limit),
            lane_end_m=tuple(lane_ends),
        )
