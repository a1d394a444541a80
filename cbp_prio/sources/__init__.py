"""Scene sources: the SUMO scene generator (`cbp_prio.sources.sumo`), the Argoverse 2 and WOMD loaders,
generated-data shards, and `load_scene_from_path`, the one way to read a scene from a path."""

from cbp_prio.sources.loading import load_scene_from_path

__all__ = ["load_scene_from_path"]
