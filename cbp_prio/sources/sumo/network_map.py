"""Per-network lane tables and resampled lane pieces, computed once per network and cached as ``.npz``.

Shapes: N lanes of the network (internal junction lanes included), Lp lane pieces, P points per piece.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt
from cbp_prio.geometry import resample_polyline
from cbp_prio.io_utils import open_atomic

LANE_PIECE_M: Final = 30.0
"""Lanes are cut into pieces of at most this length [m]."""
LANE_POINTS: Final = 16
"""Points per lane piece."""
_CACHE_VERSION: Final = 1


@dataclass(frozen=True, eq=False)
class NetworkMap:
    """Lane tables of one network.

    Attributes:
        lane_ids: (N,) str SUMO lane ids; index = lane number used everywhere else.
        lane_length_m: (N,) float lane lengths [m].
        lane_is_internal: (N,) bool lane lies inside a junction.
        lane_junction: (N,) int64 junction number the lane leads into (normal lanes: the edge's
            to-node; internal lanes: their junction).
        lane_edge: (N,) int64 edge number of the lane.
        lane_index: (N,) int64 index of the lane within its edge (0 = rightmost).
        piece_xy: (Lp, P, 2) float32 resampled lane pieces [m].
        piece_lane: (Lp,) int64 lane number of each piece.
        total_lane_km: total length of the normal lanes [km].
    """

    lane_ids: np.ndarray[Any, np.dtype[np.str_]]
    lane_length_m: NDArrayFloat
    lane_is_internal: NDArrayBool
    lane_junction: NDArrayInt
    lane_edge: NDArrayInt
    lane_index: NDArrayInt
    piece_xy: NDArrayFloat
    piece_lane: NDArrayInt
    total_lane_km: float

    def lane_lookup(self) -> dict[str, int]:
        """Map of SUMO lane id to lane number.

        Returns:
            The dict.
        """
        return {str(lane_id): i for i, lane_id in enumerate(self.lane_ids.tolist())}


def _build(net_file: Path) -> NetworkMap:
    import sumolib

    net = sumolib.net.readNet(str(net_file), withInternal=True)
    junction_num: dict[str, int] = {}
    edge_num: dict[str, int] = {}
    ids: list[str] = []
    length: list[float] = []
    internal: list[bool] = []
    junction: list[int] = []
    edge_of: list[int] = []
    index: list[int] = []
    pieces: list[NDArrayFloat] = []
    piece_lane: list[int] = []
    for edge in net.getEdges(withInternal=True):
        eid = edge.getID()
        is_int = edge.getFunction() == "internal"
        jid = eid[1:].rsplit("_", 1)[0] if is_int else edge.getToNode().getID()
        jn = junction_num.setdefault(jid, len(junction_num))
        en = edge_num.setdefault(eid, len(edge_num))
        for lane in edge.getLanes():
            n = len(ids)
            ids.append(lane.getID())
            length.append(float(lane.getLength()))
            internal.append(is_int)
            junction.append(jn)
            edge_of.append(en)
            index.append(int(lane.getIndex()))
            shape = np.asarray(lane.getShape(), dtype=np.float64)[:, :2]
            for piece in resample_polyline(shape, LANE_PIECE_M, LANE_POINTS):
                pieces.append(piece)
                piece_lane.append(n)
    length_arr = np.asarray(length, dtype=np.float64)
    internal_arr = np.asarray(internal, dtype=bool)
    return NetworkMap(
        lane_ids=np.asarray(ids, dtype=np.str_),
        lane_length_m=length_arr,
        lane_is_internal=internal_arr,
        lane_junction=np.asarray(junction, dtype=np.int64),
        lane_edge=np.asarray(edge_of, dtype=np.int64),
        lane_index=np.asarray(index, dtype=np.int64),
        piece_xy=np.asarray(pieces, dtype=np.float32).reshape(-1, LANE_POINTS, 2),
        piece_lane=np.asarray(piece_lane, dtype=np.int64),
        total_lane_km=float(length_arr[~internal_arr].sum() / 1000.0),
    )


def load_network_map(net_file: Path) -> NetworkMap:
    """Lane tables of a network, read from the cache beside it or built (and cached) with sumolib.

    Args:
        net_file: ``.net.xml``.

    Returns:
        The network map.
    """
    cache = net_file.with_name(net_file.name.replace(".net.xml", "") + f".map{_CACHE_VERSION}.npz")
    if cache.exists():
        with np.load(cache, allow_pickle=False) as d:
            return NetworkMap(
                lane_ids=d["lane_ids"], lane_length_m=d["lane_length_m"],
                lane_is_internal=d["lane_is_internal"], lane_junction=d["lane_junction"],
                lane_edge=d["lane_edge"], lane_index=d["lane_index"], piece_xy=d["piece_xy"],
                piece_lane=d["piece_lane"], total_lane_km=float(d["total_lane_km"]),
            )
    nm = _build(net_file)
    with open_atomic(cache) as fh:
        np.savez(fh, lane_ids=nm.lane_ids, lane_length_m=nm.lane_length_m,
                 lane_is_internal=nm.lane_is_internal, lane_junction=nm.lane_junction,
                 lane_edge=nm.lane_edge, lane_index=nm.lane_index, piece_xy=nm.piece_xy,
                 piece_lane=nm.piece_lane, total_lane_km=np.asarray(nm.total_lane_km))
    return nm
