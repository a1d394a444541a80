"""Real scenarios (Argoverse 2, Waymo Open Motion) -> the shard format of generated scenes.

`convert` writes a data folder that `cbp-prio train`, `evaluate`, `report` and `mine` read exactly
like one written by `cbp-prio generate` (`cbp_prio.sources.shards`: ``shard-NNNNN.npz`` files and
``index.json`` with each shard's sha256).

Work is split into *units*, each becoming one shard: for WOMD one TFRecord file (WOMD files hold
a few hundred scenarios each), for AV2 ``scenes_per_shard`` scenario folders in sorted order.
Units are numbered in sorted source order, so shard ``i`` always holds the same sources. The index
is rewritten (atomically) after every finished unit with ``"complete": false`` until the last, so
an interrupted run resumes: a unit whose shard is listed in the index with a matching sha256 is not
redone. A run on an existing folder must use the same source kind, source folder and settings.
A run holds the folder's lock (`cbp_prio.io_utils.folder_lock`: a second run on it stops, naming
the first) and first removes the ``.tmp-*`` files a killed run left.

Index fields beyond the shard format: ``generator`` (``"cbp_prio.sources.convert"``),
``source_kind`` (``av2`` / ``womd``), ``arguments``, ``summary`` (scenes, mean agents per scene,
records skipped), per shard ``sources`` (file or folder names), ``source_kind``,
``agents_per_scene`` and ``scenarios``, one per scene: WOMD `WomdScenario.metadata` (scenario id,
tracks to predict, objects of interest), AV2 scenario id, ``focal_id`` and ``scored_ids`` (the
challenge's designated tracks, `av2_scored_tracks`) as scene agent ids; AV2 also ``scenario_ids``;
``skipped`` lists the records left out (``errors="skip"``) with the reason.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final, Literal

from cbp_prio.config import FeatureConfig
from cbp_prio.scene import Scene, SceneError

SourceKind = Literal["av2", "womd"]
SOURCE_KINDS: Final = ("av2", "womd")
GENERATOR: Final = "cbp_prio.sources.convert"
CONVERT_VERSION: Final = "convert-2"
"""Bumped when the conversion of the same sources would give different scenes or index fields."""
DEFAULT_AV2_SCENES_PER_SHARD: Final = 500


class ConvertError(ValueError):
    """The source cannot be converted as asked (no scenarios found, folder of another run, ...)."""


@dataclass(frozen=True)
class ConvertConfig:
    """What a conversion reads and how it is split.

    Attributes:
        kind: ``"av2"`` or ``"womd"``.
        scenes_per_shard: AV2 scenario folders per shard (WOMD: one shard per file).
        errors: ``"raise"`` stops at the first bad scenario; ``"skip"`` leaves it out and records it.
        features: feature configuration (time step, history and future steps, lane pieces).
    """

    kind: SourceKind
    scenes_per_shard: int = DEFAULT_AV2_SCENES_PER_SHARD
    errors: Literal["raise", "skip"] = "raise"
    features: FeatureConfig = FeatureConfig()

    def __post_init__(self) -> None:
        if self.kind not in SOURCE_KINDS:
            raise ConvertError(f"kind: expected one of {SOURCE_KINDS}, got {self.kind!r}")
        if not 1 <= self.scenes_per_shard <= 10_000:
            raise ConvertError(f"scenes_per_shard: expected 1..10000, got {self.scenes_per_shard}")
        if self.errors not in ("raise", "skip"):
            raise ConvertError(f"errors: expected 'raise' or 'skip', got {self.errors!r}")


def find_units(kind: SourceKind, src: str | os.PathLike[str], scenes_per_shard: int) -> list[list[Path]]:
    """The sources of each shard, in shard order.

    Args:
        kind: ``"av2"``: ``src`` is one scenario folder or a folder holding scenario folders (at any
            depth, as the AV2 ``train/``, ``val/`` splits); ``"womd"``: ``src`` is one TFRecord file or
            a folder holding files whose name contains ``.tfrecord`` (at any depth).
        src: the source path.
        scenes_per_shard: AV2 folders per unit.

    Returns:
        Per unit, the paths it converts (sorted).

    Raises:
        FileNotFoundError: ``src`` does not exist.
        ConvertError: no scenario under ``src``.
    """
    root = Path(src)
    if not root.exists():
        raise FileNotFoundError(f"{root}: source does not exist")
    if kind == "womd":
        files = [root] if root.is_file() else sorted(p for p in root.rglob("*.tfrecord*") if p.is_file())
        if not files:
            raise ConvertError(f"{root}: no WOMD TFRecord file (name containing '.tfrecord')")
        return [[f] for f in files]
    if root.is_file():
        raise ConvertError(f"{root}: an AV2 source is a scenario folder or a folder of them, not a file")
    folders = sorted({p.parent for p in root.rglob("scenario_*.parquet")})
    if not folders:
        raise ConvertError(f"{root}: no AV2 scenario folder (scenario_<id>.parquet) found")
    return [folders[i : i + scenes_per_shard] for i in range(0, len(folders), scenes_per_shard)]


def _unit_scenes(sources: Sequence[Path], config: ConvertConfig) -> tuple[list[Scene], list[dict[str, Any]], list[str]]:
    """Scenes of one unit, their per-scene metadata and the skipped records (reasons)."""
    scenes: list[Scene] = []
    meta: list[dict[str, Any]] = []
    skipped: list[str] = []
    if config.kind == "womd":
        from cbp_prio.sources.womd import iter_scenarios

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for item in iter_scenarios(sources[0], config.features, config.errors):
                scenes.append(item.scene)
                meta.append(item.metadata())
        skipped += [str(w.message).removeprefix("skipped: ") for w in caught if str(w.message).startswith("skipped:")]
        return scenes, meta, skipped
    from cbp_prio.sources.av2 import load_scenario

    for folder in sources:
        try:
            scene = load_scenario(folder, config.features)
            meta.append({"scenario_id": folder.name, "source": folder.name} | av2_scored_tracks(folder, scene))
            scenes.append(scene)
        except (OSError, ValueError) as e:  # SceneError, a missing file, corrupt parquet (ArrowInvalid) or JSON
            if config.errors == "raise":
                raise SceneError(f"{folder}: {e}") from e
            skipped.append(f"{folder}: {type(e).__name__}: {e}")
    return scenes, meta, skipped


AV2_CATEGORY_SCORED: Final = 2
"""AV2 ``object_category`` of tracks scored in the multi-agent challenge."""
AV2_CATEGORY_FOCAL: Final = 3
"""AV2 ``object_category`` of the focal track (the single-agent challenge's scored track)."""


def av2_scored_tracks(folder: Path, scene: Scene) -> dict[str, Any]:
    """The AV2 challenge's designated tracks of a scenario, as agent ids of its scene.

    Args:
        folder: the scenario folder.
        scene: its scene (`cbp_prio.sources.av2.load_scenario`; ``id_names`` hold the track ids).

    Returns:
        ``{"focal_id": int | None, "scored_ids": [int, ...]}`` (ids absent from the scene are left out).
    """
    import numpy as np
    import pyarrow.parquet as pq

    from cbp_prio.sources.av2 import scenario_files

    parquet, _ = scenario_files(folder)
    table = pq.read_table(parquet, columns=["track_id", "object_category"])
    names = table.column("track_id").to_numpy(zero_copy_only=False).astype(str)
    category = table.column("object_category").to_numpy()
    if scene.id_names is None:
        raise SceneError(f"{folder}: scene has no id_names (not read by the AV2 loader?)")
    id_of = dict(zip(scene.id_names.tolist(), scene.ids.tolist(), strict=True))
    scored_mask = np.isin(category, (AV2_CATEGORY_SCORED, AV2_CATEGORY_FOCAL))
    focal = sorted({id_of[n] for n in names[category == AV2_CATEGORY_FOCAL] if n in id_of})
    scored = sorted({id_of[n] for n in names[scored_mask] if n in id_of})
    return {"focal_id": int(focal[0]) if focal else None, "scored_ids": [int(i) for i in scored]}


def convert_unit(job: tuple[int, list[str], str, ConvertConfig]) -> dict[str, Any]:
    """Convert one unit to one shard (a worker's task).

    Args:
        job: ``(unit number, source paths, output folder, config)``.

    Returns:
        The unit's index record: ``unit``, ``sources``, ``skipped`` and, when it has scenes, the
        shard fields ``file``, ``num_scenes``, ``sha256``, ``agents_per_scene``, ``source_kind``
        (+ ``scenarios`` for WOMD).
    """
    from cbp_prio.sources.shards import shard_name, write_shard

    unit, sources, out, config = job
    paths = [Path(s) for s in sources]
    scenes, meta, skipped = _unit_scenes(paths, config)
    rec: dict[str, Any] = {"unit": unit, "sources": [p.name for p in paths], "skipped": skipped}
    if scenes:
        name = shard_name(unit)
        rec.update(
            file=name,
            num_scenes=len(scenes),
            sha256=write_shard(Path(out) / name, scenes),
            agents_per_scene=[s.num_agents for s in scenes],
            source_kind=config.kind,
        )
        if config.kind == "womd":
            rec["scenarios"] = meta
        else:  # per scene: scenario_id, source, focal_id, scored_ids
            rec["scenario_ids"] = [m["scenario_id"] for m in meta]
            rec["scenarios"] = meta
    return rec


def _arguments(src: Path, config: ConvertConfig) -> dict[str, Any]:
    return {
        "source": str(src.resolve()),
        "kind": config.kind,
        "scenes_per_shard": config.scenes_per_shard,
        "errors": config.errors,
        "features": asdict(config.features),
        "version": CONVERT_VERSION,
    }


def _build_index(arguments: dict[str, Any], units: dict[int, dict[str, Any]], complete: bool) -> dict[str, Any]:
    done = [units[u] for u in sorted(units)]
    shards = [{k: v for k, v in rec.items() if k != "skipped"} for rec in done if "file" in rec]
    num_scenes = sum(int(r["num_scenes"]) for r in shards)
    agents = sum(sum(r["agents_per_scene"]) for r in shards)
    skipped = [s for rec in done for s in rec["skipped"]]
    return {
        "format": "cbp-prio-shards",
        "generator": GENERATOR,
        "generator_version": CONVERT_VERSION,
        "source_kind": arguments["kind"],
        "arguments": arguments,
        "seed_policy": None,
        "complete": complete,
        "units_done": [
            {"unit": r["unit"], "sources": r["sources"], "file": r.get("file"), "skipped": r["skipped"]} for r in done
        ],
        "shards": shards,
        "skipped": skipped,
        "summary": {
            "num_scenes": num_scenes,
            "mean_agents_per_scene": agents / num_scenes if num_scenes else None,
            "records_skipped": len(skipped),
            "source_kind": arguments["kind"],
        },
    }


def _resume_state(out: Path, arguments: dict[str, Any]) -> dict[int, dict[str, Any]]:
    """Units already converted in ``out`` (checked against the index and the shard hashes)."""
    from cbp_prio.sources.shards import INDEX_NAME, file_sha256, load_index

    if not (out / INDEX_NAME).exists():
        return {}
    index = load_index(out)
    if index.get("generator") != GENERATOR or index.get("arguments") != arguments:
        raise ConvertError(
            f"{out}: holds data of another run ({index.get('generator')}, arguments differ); use a new --out"
        )
    shard_of = {int(r["unit"]): r for r in index["shards"]}
    done: dict[int, dict[str, Any]] = {}
    for u in index.get("units_done", []):
        unit = int(u["unit"])
        rec: dict[str, Any] = {"unit": unit, "sources": list(u["sources"]), "skipped": list(u.get("skipped", []))}
        if u.get("file") is not None:
            shard = shard_of.get(unit)
            path = out / str(u["file"])
            if shard is None or not path.is_file() or file_sha256(path) != shard.get("sha256"):
                continue  # missing or changed shard: convert the unit again
            rec.update(shard)
        done[unit] = rec
    return done


def convert(
    src: str | os.PathLike[str],
    out: str | os.PathLike[str],
    config: ConvertConfig,
    workers: int = 1,
    progress: bool = True,
) -> dict[str, Any]:
    """Convert a folder (or file) of real scenarios to a shard data folder; resumes an interrupted run.

    Args:
        src: AV2 scenario folder(s) or WOMD TFRecord file(s) (see `find_units`).
        out: the data folder to write.
        config: what to read and how to split it.
        workers: processes converting units in parallel.
        progress: show a progress bar.

    Returns:
        The final index.

    Raises:
        FileNotFoundError: ``src`` does not exist.
        ConvertError: nothing to convert, or ``out`` holds another run.
        SceneError: (``errors="raise"``) a bad scenario; the message names the file (and record).
        FolderLockedError: another run holds ``out``.
    """
    from cbp_prio.io_utils import folder_lock, remove_leftovers

    root, out_dir = Path(src), Path(out)
    units = find_units(config.kind, root, config.scenes_per_shard)
    with folder_lock(out_dir, f"cbp-prio convert --from {config.kind}"):
        remove_leftovers(out_dir)
        return _convert_locked(root, out_dir, units, config, workers, progress)


def _convert_locked(
    root: Path, out_dir: Path, units: list[list[Path]], config: ConvertConfig, workers: int, progress: bool
) -> dict[str, Any]:
    from tqdm import tqdm

    from cbp_prio.sources.shards import write_index

    arguments = _arguments(root, config)
    done = _resume_state(out_dir, arguments)
    for i, rec in done.items():
        if i >= len(units) or rec["sources"] != [p.name for p in units[i]]:
            raise ConvertError(f"{out_dir}: unit {i} came from other sources ({root} changed); use a new --out")
    todo = [(i, [str(p) for p in paths], str(out_dir), config) for i, paths in enumerate(units) if i not in done]
    out_dir.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=len(units), initial=len(units) - len(todo), desc=f"convert {config.kind}", unit="unit",
               disable=not progress)
    results: Iterator[dict[str, Any]]
    pool = ProcessPoolExecutor(max_workers=workers) if workers > 1 and len(todo) > 1 else None
    try:
        results = pool.map(convert_unit, todo) if pool is not None else map(convert_unit, todo)
        for rec in results:
            done[int(rec["unit"])] = rec
            write_index(out_dir, _build_index(arguments, done, complete=False))
            bar.update(1)
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    index = _build_index(arguments, done, complete=True)
    if not index["shards"]:
        raise ConvertError(f"{root}: no scenario could be converted ({len(index['skipped'])} skipped)")
    write_index(out_dir, index)
    return index
