"""The labelled (ego, agent) pairs of a counterfactual folder as one table of scores and labels.

One row per labelled pair (`cbp_prio.causal.labels`: the agents with a removal branch that the model
keeps), with every per-pair score `cbp_prio.pair_scores` computes (the KL of each ego maneuver, the
removal effect, the pair geometry), the default ``mi`` score of `cbp_prio.select`, and the three
labels. The combiner (`cbp_prio.combiner`) is fitted on the table of a *training-network* folder;
`cbp_prio.causal.bench` ranks the held-out folder with the same functions, never with this table's
labels.

Columns (`PairTable.columns`): ``mi``, ``kl_<maneuver>`` for each `cbp_prio.maneuvers.MANEUVERS` entry
(0 where the scene does not allow the maneuver), ``reacts`` (their max), ``affects``,
``affects_shift_m``, the `cbp_prio.pair_scores.GEOMETRY_FEATURES`, ``affects_plan`` and ``kl_agent_<maneuver>``
for each `cbp_prio.maneuvers.AGENT_MANEUVERS` entry.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt
from cbp_prio.causal.labels import LabelThresholds, iter_labels
from cbp_prio.io_utils import write_bytes_atomic
from cbp_prio.maneuvers import AGENT_MANEUVERS, MANEUVERS
from cbp_prio.pair_scores import GEOMETRY_FEATURES, PairScoreConfig
from cbp_prio.runtime import Predictor
from cbp_prio.scene import Scene

LABEL_COLUMNS: Final = ("reacts_to_ego", "affects_ego", "either")


@dataclass(frozen=True, eq=False)
class PairTable:
    """Scores and labels of labelled pairs. R rows.

    Attributes:
        columns: the score names.
        values: (R, len(columns)) float64 scores.
        labels: label name -> (R,) bool.
        scene: (R,) int64 scene number (index order) of each row.
        network_kind: (R,) str network kind of each row's scene.
    """

    columns: tuple[str, ...]
    values: NDArrayFloat
    labels: dict[str, NDArrayBool]
    scene: NDArrayInt
    network_kind: np.ndarray[Any, np.dtype[np.str_]]

    def column(self, name: str) -> NDArrayFloat:
        """(R,) one score column."""
        return np.asarray(self.values[:, self.columns.index(name)])

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the table as an ``.npz`` (atomically).

        Args:
            path: the file.
        """
        import io

        buf = io.BytesIO()
        arrays: dict[str, np.ndarray[Any, Any]] = {
            "columns": np.asarray(self.columns), "values": self.values, "scene": self.scene,
            "network_kind": self.network_kind, **{f"label_{k}": v for k, v in self.labels.items()}}
        np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
        write_bytes_atomic(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> PairTable:
        """Read a table written by `save`.

        Args:
            path: the file.

        Returns:
            The table.
        """
        with np.load(path, allow_pickle=False) as z:
            return cls(columns=tuple(str(c) for c in z["columns"]), values=z["values"],
                       labels={k: z[f"label_{k}"] for k in LABEL_COLUMNS}, scene=z["scene"],
                       network_kind=z["network_kind"])


def score_columns() -> tuple[str, ...]:
    """The table's score columns, in order."""
    return ("mi", *(f"kl_{m}" for m in MANEUVERS), "reacts", "affects", "affects_shift_m", *GEOMETRY_FEATURES,
            "affects_plan", *(f"kl_agent_{m}" for m in AGENT_MANEUVERS))


def scene_scores(scene: Scene, predictor: Predictor, ids: NDArrayInt, config: PairScoreConfig,
                 seed: int = 0) -> NDArrayFloat:
    """The score columns (`score_columns`) of the given agents of a scene.

    Args:
        scene: the scene.
        predictor: the model.
        ids: (N,) scene ids of kept agents (not the ego).
        config: pair-score knobs.
        seed: seed of ``select``'s MI.

    Returns:
        (N, len(score_columns())) float64.
    """
    from cbp_prio.pair_scores import pair_signals
    from cbp_prio.selection import combined_inputs, select

    sel = select(scene, scene.num_agents, predictor=predictor, strategy="mi", seed=seed)
    encoded = sel.encoded
    assert encoded is not None
    mi = np.asarray([sel.scores[int(i)] for i in encoded.ids[1:]], dtype=np.float64)
    values = {"mi": mi, **combined_inputs(pair_signals(predictor, encoded, config))}  # name -> (C,)
    pos = encoded.indices_of(ids) - 1  # candidate positions
    zeros = np.zeros(encoded.num_agents - 1)
    return np.stack([values.get(c, zeros)[pos] for c in score_columns()], axis=-1)


def build_pair_table(
    data_dir: str | os.PathLike[str],
    predictor: Predictor,
    config: PairScoreConfig = PairScoreConfig(removal_limit=20),  # noqa: B008 - frozen
    thresholds: LabelThresholds = LabelThresholds(),  # noqa: B008 - frozen
    max_scenes: int | None = None,
    progress: bool = True,
) -> PairTable:
    """Score every labelled pair of a counterfactual folder.

    Args:
        data_dir: the folder.
        predictor: the model.
        config: pair-score knobs (the default removes the 20 nearest: every labelled agent).
        thresholds: label thresholds.
        max_scenes: the first scenes only.
        progress: show a progress bar.

    Returns:
        The table.
    """
    from tqdm import tqdm

    rows: list[NDArrayFloat] = []
    labels: dict[str, list[NDArrayBool]] = {k: [] for k in LABEL_COLUMNS}
    scene_no: list[NDArrayInt] = []
    kinds: list[str] = []
    bar = tqdm(total=max_scenes, unit="scene", disable=not progress)
    for n, (scene, _record, lab) in enumerate(iter_labels(data_dir, thresholds)):
        if max_scenes is not None and n >= max_scenes:
            break
        bar.update(1)
        kept = set(predictor.features(scene).agent_index.tolist())
        idx = np.asarray([i for i in np.flatnonzero(lab.labelled) if int(i) in kept], dtype=np.int64)
        if idx.size == 0:
            continue
        rows.append(scene_scores(scene, predictor, scene.ids[idx].astype(np.int64), config))
        for k in LABEL_COLUMNS:
            labels[k].append(getattr(lab, k)[idx])
        scene_no.append(np.full(idx.size, n, np.int64))
        kinds += [lab.network_kind] * idx.size
    bar.close()
    cols = score_columns()
    return PairTable(
        columns=cols,
        values=np.concatenate(rows) if rows else np.zeros((0, len(cols))),
        labels={k: np.concatenate(v) if v else np.zeros(0, bool) for k, v in labels.items()},
        scene=np.concatenate(scene_no) if scene_no else np.zeros(0, np.int64),
        network_kind=np.asarray(kinds, dtype=np.str_),
    )
