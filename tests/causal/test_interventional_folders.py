"""`cbp_prio.model.interventional.materialise`: branch scenes of one or several counterfactual folders."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cbp_prio.model.interventional import materialise
from cbp_prio.sources.shards import read_shard


def test_several_counterfactual_folders_go_into_one_shard_folder(cf_folder: Path, tmp_path: Path) -> None:
    """Two sources give every branch scene of each, under prefixed names, equal to the one-source output;
    two sources with the same folder name (their shards would collide) are refused."""
    one = json.loads(materialise(cf_folder, tmp_path / "one", progress=False).read_text())
    other = tmp_path / "cf-b"
    shutil.copytree(cf_folder, other)
    two = json.loads(materialise([cf_folder, other], tmp_path / "two", progress=False).read_text())
    files = [r["file"] for r in one["shards"]]
    assert sum(r["num_scenes"] for r in one["shards"]) > 0
    assert [r["file"] for r in two["shards"]] == [f"{cf_folder.name}-{f}" for f in files] + [f"cf-b-{f}" for f in files]
    assert sum(r["num_scenes"] for r in two["shards"]) == 2 * sum(r["num_scenes"] for r in one["shards"])
    assert two["source"] == [str(cf_folder), str(other)]
    for f in files:
        a = read_shard(tmp_path / "one" / f)
        for prefix in (cf_folder.name, "cf-b"):
            b = read_shard(tmp_path / "two" / f"{prefix}-{f}")
            assert len(a) == len(b)
            for x, y in zip(a, b, strict=True):
                np.testing.assert_array_equal(x.future_xy, y.future_xy)
    with pytest.raises(ValueError, match="distinct names"):
        materialise([cf_folder, tmp_path / "x" / cf_folder.name], tmp_path / "three", progress=False)
