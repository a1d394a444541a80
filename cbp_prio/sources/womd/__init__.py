"""Waymo Open Motion Dataset (WOMD) scenarios: TFRecord framing, the `Scenario` schema subset, `Scene` conversion.

`load_scenarios(path)` yields the scenes of one ``scenario/`` TFRecord file; `iter_scenarios` yields
them with their metadata (scenario id, tracks to predict, objects of interest). Needs the ``womd``
extra (protobuf, google-crc32c); TensorFlow is not used.
"""

from cbp_prio.sources.womd.scenario import (
    WomdScenario,
    iter_scenarios,
    load_scenarios,
    scenario_to_scene,
)
from cbp_prio.sources.womd.tfrecord import RecordError, read_records, write_records

__all__ = [
    "RecordError",
    "WomdScenario",
    "iter_scenarios",
    "load_scenarios",
    "read_records",
    "scenario_to_scene",
    "write_records",
]
