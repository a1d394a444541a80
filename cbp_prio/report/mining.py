"""Scoring many scenes with a progress bar, ranking the pairs, and drawing the top ones (``report`` and ``mine``).

Shapes: M pairs.
"""

from __future__ import annotations

import functools
import os
import re
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from cbp_prio.array_types import NDArrayInt
from cbp_prio.report.pairs import PairConfig, PairTable, SceneRef, pair_prediction, parse_key, score_scene
from cbp_prio.runtime import Predictor
from cbp_prio.scene import Scene

T = TypeVar("T")


def progress(items: Iterable[T], total: int | None, desc: str, enabled: bool = True) -> Iterator[T]:
    """Wrap an iterable in a tqdm progress bar (plain iteration when tqdm is absent or disabled).

    Args:
        items: the iterable.
        total: its length, if known.
        desc: bar label.
        enabled: show the bar.

    Returns:
        An iterator over ``items``.
    """
    if enabled:
        try:
            from tqdm import tqdm
        except ImportError:  # tqdm comes with the train/sim extras; the core works without it
            pass
        else:
            return iter(tqdm(items, total=total, desc=desc, unit="scene", dynamic_ncols=True))
    return iter(items)


def score_scenes(
    predictor: Predictor,
    scenes: Iterable[tuple[SceneRef, Scene]],
    total: int | None,
    config: PairConfig | None = None,
    show_progress: bool = True,
    on_scene: Callable[[SceneRef, Scene, PairTable], None] | None = None,
    desc: str = "pairs",
) -> PairTable:
    """Score the pairs of many scenes (`score_scene`) with a progress bar.

    Args:
        predictor: the ONNX model.
        scenes: ``(ref, scene)`` items (e.g. `cbp_prio.report.pairs.iter_scene_refs`).
        total: number of scenes, for the bar.
        config: scoring knobs (default `PairConfig()`).
        show_progress: show the bar.
        on_scene: called with every scene and its pairs after it is scored (e.g. to run other
            experiments on it).
        desc: bar label.

    Returns:
        All pairs, in scene order.
    """
    cfg = PairConfig() if config is None else config
    tables = []
    for ref, scene in progress(scenes, total, desc, show_progress):
        pairs = score_scene(predictor, scene, ref, cfg)
        tables.append(pairs)
        if on_scene is not None:
            on_scene(ref, scene, pairs)
    return PairTable.concat(tables)


def top_rows(
    table: PairTable, column: str, k: int, distinct: str = "pair", mask: np.ndarray | None = None
) -> NDArrayInt:
    """Row indices of the ``k`` largest values of a column, skipping repeats.

    Args:
        table: the pairs.
        column: a numeric column (``mi``, ``delta_wade``, ...).
        k: rows wanted.
        distinct: ``"pair"`` skips a row whose unordered (scene, query, target) pair was taken already
            (MI is symmetric, so (A, B) and (B, A) score alike); ``"scene"`` takes one row per scene;
            ``"none"`` takes rows as ranked.
        mask: (M,) rows allowed (None = all).

    Returns:
        Up to ``k`` row indices, best first (rows with a NaN value are never taken).
    """
    v = np.asarray(table[column], dtype=np.float64)
    allowed = np.isfinite(v) if mask is None else np.isfinite(v) & np.asarray(mask, dtype=bool)
    order = np.flatnonzero(allowed)[np.argsort(-v[allowed], kind="stable")]
    seen: set[Any] = set()
    out: list[int] = []
    for i in order.tolist():
        if len(out) >= k:
            break
        scene = str(table["scene"][i])
        q, t = int(table["query_id"][i]), int(table["target_id"][i])
        key: Any = {"pair": (scene, min(q, t), max(q, t)), "scene": scene}.get(distinct, i)
        if key in seen:
            continue
        seen.add(key)
        out.append(i)
    return np.asarray(out, dtype=np.int64)


@functools.lru_cache(maxsize=4)
def _shard(path: str) -> list[Scene]:
    from cbp_prio.sources.shards import read_shard

    return read_shard(path)


def scene_of(data_dir: str | os.PathLike[str], key: str) -> Scene:
    """A scene by its ``scene`` key, reading shards through a small cache.

    Args:
        data_dir: the data folder.
        key: ``"<shard>:<index>"``.

    Returns:
        The scene.
    """
    ref = parse_key(key)
    return _shard(str(Path(data_dir) / ref.shard))[ref.index]


def slug(text: str) -> str:
    """A file-name-safe version of a text.

    Args:
        text: anything.

    Returns:
        Letters, digits, ``-`` and ``_`` only.
    """
    return re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_")


def draw_row(
    predictor: Predictor,
    scene: Scene,
    row: dict[str, Any],
    path: str | os.PathLike[str],
    label: str,
    config: PairConfig | None = None,
) -> Path:
    """Draw one scored pair, marginal vs conditional (`cbp_prio.report.figures.pair_figure`).

    Args:
        predictor: the model that scored it.
        scene: its scene.
        row: the pair's row (`PairTable.row`).
        path: destination PNG.
        label: what the figure shows (title prefix).
        config: the scoring knobs (same prediction sets as the scoring; default `PairConfig()`).

    Returns:
        The path written.
    """
    from cbp_prio.report.figures import pair_figure

    q, t = int(row["query_id"]), int(row["target_id"])
    pred = pair_prediction(predictor, scene, q, t, PairConfig() if config is None else config)
    title = (
        f"{label} — {row['scene']}, query {q}{' (ego)' if row.get('query_is_ego') else ''} → target {t}"
        f"{' (ego)' if t == scene.ego_id else ''}: "
        f"MI {row['mi']:.3f} nats, KL|truth {row['kl_gt']:.3f} nats, ΔwADE {row['delta_wade']:.2f} m"
    )
    return pair_figure(scene, q, t, pred, path, title, stats=row)
