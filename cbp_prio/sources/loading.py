"""One scene from a path, whatever holds it: the single scene loader of every command.

`load_scene_from_path` dispatches on what the path is:

==========================================  ==================================================
path                                        scene
==========================================  ==================================================
folder with ``index.json``                  scene ``index`` of a generated data folder, counted
                                            across its shards in index order (`shards`)
other folder                                the Argoverse 2 scenario in it (`av2.load_scenario`)
``scenario_<id>.parquet``                   the AV2 scenario of that file's folder
``*.npz`` holding ``format_version.npy``    a scene file (`cbp_prio.scene.load_scene`)
other ``*.npz``                             scene ``index`` of a shard (`shards.read_shard`)
``*.tfrecord*``                             record ``index`` of a WOMD file (`womd.load_scenarios`)
==========================================  ==================================================

A container of several scenes (data folder, shard, TFRecord) needs ``index`` unless it holds
exactly one scene; a single-scene source accepts ``index`` None or 0. New formats are added as
one entry of `FILE_LOADERS`.
"""

from __future__ import annotations

import fnmatch
import itertools
import os
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Final

from cbp_prio.config import FeatureConfig
from cbp_prio.scene import Scene, SceneError, load_scene

FileLoader = Callable[[Path, "int | None", "FeatureConfig | None"], Scene]
"""``loader(path, index, config) -> Scene`` for one kind of file."""


def _pick(path: Path, count: int, index: int | None, what: str) -> int:
    """The position to read in a container of ``count`` scenes (``index`` checked)."""
    if index is None:
        if count != 1:
            raise SceneError(f"{path}: {what} holds {count} scenes; pick one with an index (0..{count - 1})")
        return 0
    if not 0 <= index < count:
        raise SceneError(f"{path}: index {index} out of range ({what} holds {count} scenes)")
    return index


def _single(path: Path, index: int | None) -> None:
    if index not in (None, 0):
        raise SceneError(f"{path}: holds a single scene, index {index} does not exist")


def _npz(path: Path, index: int | None, config: FeatureConfig | None) -> Scene:
    from cbp_prio.sources.shards import read_shard

    try:
        with zipfile.ZipFile(path) as zf:
            is_scene_file = "format_version.npy" in zf.namelist()
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise SceneError(f"{path}: not a scene or shard file ({type(e).__name__}: {e})") from e
    if is_scene_file:
        _single(path, index)
        return load_scene(path)
    scenes = read_shard(path)
    return scenes[_pick(path, len(scenes), index, "shard")]


def _parquet(path: Path, index: int | None, config: FeatureConfig | None) -> Scene:
    from cbp_prio.sources.av2 import load_scenario, scenario_files

    _single(path, index)
    parquet, _ = scenario_files(path.parent)
    if parquet.resolve() != path.resolve():
        raise SceneError(f"{path}: not the scenario of its folder ({parquet.name}); pass the folder")
    return load_scenario(path.parent, config)


def _tfrecord(path: Path, index: int | None, config: FeatureConfig | None) -> Scene:
    from cbp_prio.sources.womd import load_scenarios

    scenes = load_scenarios(path, config=config)
    if index is None:
        first = list(itertools.islice(scenes, 2))
        if len(first) != 1:
            what = "no scene" if not first else "several scenes; pick one with an index"
            raise SceneError(f"{path}: the TFRecord file holds {what}")
        return first[0]
    if index < 0:
        raise SceneError(f"{path}: index {index} out of range")
    found = next(itertools.islice(scenes, index, None), None)
    if found is None:
        raise SceneError(f"{path}: index {index} out of range (the TFRecord file holds fewer scenes)")
    return found


FILE_LOADERS: Final[dict[str, FileLoader]] = {
    "*.npz": _npz,
    "*.parquet": _parquet,
    "*.tfrecord*": _tfrecord,
}
"""File-name pattern (`fnmatch`, case-sensitive, first match wins) -> loader."""


def _data_folder(folder: Path, index: int | None) -> Scene:
    from cbp_prio.sources.shards import load_index, read_shard

    shards = load_index(folder)["shards"]
    counts = [int(rec["num_scenes"]) for rec in shards]
    position = _pick(folder, sum(counts), index, "data folder")
    for rec, count in zip(shards, counts, strict=True):
        if position < count:
            scenes = read_shard(folder / rec["file"])
            if len(scenes) != count:
                raise SceneError(f"{folder / rec['file']}: holds {len(scenes)} scenes, index.json says {count}")
            return scenes[position]
        position -= count
    raise AssertionError("unreachable: position checked against the total")


def load_scene_from_path(
    path: str | os.PathLike[str], index: int | None = None, config: FeatureConfig | None = None
) -> Scene:
    """Read one scene from a data folder, AV2 folder or parquet, scene or shard ``.npz``, or WOMD TFRecord.

    Args:
        path: the file or folder (see the module docstring for the dispatch).
        index: scene number inside a container of several scenes (None: it must hold exactly one).
        config: feature configuration for the sources that resample (AV2, WOMD); default
            `FeatureConfig()`. Stored scenes (npz, shards) are returned as stored.

    Returns:
        The validated scene.

    Raises:
        FileNotFoundError: the path does not exist (or an AV2 folder lacks its files).
        SceneError: unknown file kind, unreadable or invalid content, or a missing / out-of-range
            index; the message names the path.
        OSError: a shard file is corrupt (`cbp_prio.sources.shards.ShardError`).
    """
    p = Path(path)
    if isinstance(index, bool) or (index is not None and not isinstance(index, int)):
        raise SceneError(f"{p}: index must be an int, got {type(index).__name__}")
    if p.is_dir():
        if (p / "index.json").is_file():
            return _data_folder(p, index)
        from cbp_prio.sources.av2 import load_scenario

        _single(p, index)
        return load_scenario(p, config)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such scene file or folder")
    for pattern, loader in FILE_LOADERS.items():
        if fnmatch.fnmatchcase(p.name, pattern):
            return loader(p, index, config)
    known = ", ".join(FILE_LOADERS)
    raise SceneError(f"{p}: unknown scene file kind (known: folders, {known})")
