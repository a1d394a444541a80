"""`generate` and `convert` pass every state a killed run leaves, and a folder in use is locked.

Reproducers: an empty ``_networks/unit-*.vtypes.add.xml`` failed every rerun in SUMO; ``.tmp-*`` and
``.build-*`` leftovers were never cleaned; two runs on one ``--out`` (or two units in parallel)
shared randomTrips' ``routes.rou.xml``; a second run was not told that the folder was in use. And
the property that held: ``generate`` killed at a seeded random point resumes to the bytes of the
run that was never interrupted.
"""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("libsumo")
pytest.importorskip("sumolib")

from cbp_prio.cli import main  # noqa: E402
from cbp_prio.io_utils import LOCK_NAME, FolderLockedError  # noqa: E402
from cbp_prio.sources.sumo import demand  # noqa: E402
from cbp_prio.sources.sumo.generate import NETWORK_DIR, GenerateConfig, generate  # noqa: E402
from tests.sources.processes import held_lock, kill_at_random_point  # noqa: E402

# seed 2008: unit 0 is a roundabout (small and fast); one simulation fills the three shards
CFG = GenerateConfig(scenes=3, seed=2008, shard_size=1, shards_per_unit=3, warmup_s=20.0, cut_every_s=1.0)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    """A run that was never interrupted, and its duration [s]."""
    out = tmp_path_factory.mktemp("reference") / "data"
    t0 = time.perf_counter()
    assert generate(out, CFG, progress=False)["complete"]
    return out, time.perf_counter() - t0


def _index(folder: Path) -> dict[str, Any]:
    index = json.loads((folder / "index.json").read_text())
    index.pop("runs")  # wall times and load averages of the invocations
    return index


def assert_same_data(folder: Path, reference: Path) -> None:
    """Byte-identical shards and index (but for the runs' timings), nothing a run left behind."""
    names = sorted(p.name for p in reference.glob("shard-*.npz"))
    assert sorted(p.name for p in folder.glob("shard-*.npz")) == names
    for name in names:
        assert (folder / name).read_bytes() == (reference / name).read_bytes(), name
    assert _index(folder) == _index(reference)
    left = [p.name for d in (folder, folder / NETWORK_DIR) for p in d.iterdir() if p.name.startswith(".")]
    assert left == []


def test_write_vtypes_replaces_an_empty_or_damaged_file(tmp_path: Path) -> None:
    path = tmp_path / "unit-1.vtypes.add.xml"
    path.write_text("")
    assert demand.write_vtypes(path, np.random.default_rng([1, 1]), 0.07)
    text = path.read_text()
    assert text == demand.vtypes_text(np.random.default_rng([1, 1]), 0.07) and text.rstrip().endswith("</additional>")
    assert not demand.write_vtypes(path, np.random.default_rng([1, 1]), 0.07)  # complete: kept
    path.write_text(text[: len(text) // 2])
    assert demand.write_vtypes(path, np.random.default_rng([1, 1]), 0.07) and path.read_text() == text


def test_a_rerun_passes_every_state_a_killed_run_leaves(reference: tuple[Path, float], tmp_path: Path) -> None:
    ref, _ = reference
    work = tmp_path / "data"
    shutil.copytree(ref, work)
    nets = work / NETWORK_DIR
    (work / "shard-00001.npz").unlink()
    (next(nets.glob("unit-*.vtypes.add.xml"))).write_text("")  # every rerun failed in SUMO on this
    (work / ".tmp-abc.npz").write_bytes(b"half a shard")
    (work / ".tmp-xyz").mkdir()  # an interrupted atomic folder
    (nets / ".build-q1w2").mkdir()  # an interrupted netgenerate / randomTrips scratch folder
    (nets / ".build-q1w2" / "routes.rou.xml").write_text("<routes")
    (nets / ".tmp-123.trips.xml").write_text("<trips")
    (work / LOCK_NAME).write_text(json.dumps({"pid": 999_999_999, "command": "killed"}))  # its owner is dead
    assert generate(work, CFG, progress=False)["complete"]
    assert_same_data(work, ref)


def test_parallel_units_never_share_randomtrips_files(reference: tuple[Path, float], tmp_path: Path) -> None:
    ref, _ = reference
    net = next((ref / NETWORK_DIR).glob("net-*.net.xml"))
    spec = demand.DemandSpec(period_s=2.0, fringe_factor=5.0, truck_share=0.05)
    errors: list[BaseException] = []

    def trips(k: int) -> None:
        try:
            demand.write_trips(net, tmp_path / f"unit-{k}.trips.xml", k, spec, 60.0)
        except BaseException as e:  # collected: the other thread must finish too
            errors.append(e)

    threads = [threading.Thread(target=trips, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["unit-0.trips.xml", "unit-1.trips.xml"]


def test_a_second_run_on_a_folder_in_use_refuses_naming_the_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "data"
    with held_lock(out, "cbp-prio generate") as pid:
        with pytest.raises(FolderLockedError, match=rf"data: in use by pid {pid} \(cbp-prio generate on host"):
            generate(out, CFG, progress=False)
        rc = main(["generate", "--out", str(out), "--scenes", "3", "--seed", "2008", "--workers", "1",
                   "--no-progress"])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and err[0].startswith("cbp-prio generate: error: "), err
        assert str(pid) in err[0]
    assert not (out / "index.json").exists()  # the refused runs wrote nothing


_KILLED_RUN = """
import json, sys
from pathlib import Path
from cbp_prio.sources.sumo.generate import GenerateConfig, generate
from cbp_prio.sources.sumo.scenes import CutConfig
args = json.loads(sys.argv[2])
args["cut"] = CutConfig(**args["cut"])
generate(Path(sys.argv[1]), GenerateConfig(**args), progress=False)
"""


def test_generate_killed_at_a_random_point_resumes_identically(reference: tuple[Path, float], tmp_path: Path) -> None:
    ref, seconds = reference
    out = tmp_path / "data"
    kill_at_random_point(_KILLED_RUN, [str(out), json.dumps(CFG.to_json())], out, seconds, seed=33,
                         log=tmp_path / "killed-run.log")  # in network build, demand, simulation or writing
    assert generate(out, CFG, progress=False)["complete"]
    assert_same_data(out, ref)


def test_convert_removes_what_a_killed_run_left(tmp_path: Path) -> None:
    pytest.importorskip("google.protobuf")
    from cbp_prio.sources.convert import ConvertConfig, convert
    from tests.sources.womd_records import make_scenario, write_womd

    src = tmp_path / "womd"
    src.mkdir()
    write_womd(src / "a.tfrecord-00000-of-00001", [make_scenario("a")])
    out = tmp_path / "data"
    out.mkdir()
    (out / ".tmp-k1l2.npz").write_bytes(b"half a shard")
    (out / LOCK_NAME).write_text("{}")  # left by a killed run: no process holds it
    index = convert(src, out, ConvertConfig("womd"), progress=False)
    assert index["complete"]
    assert sorted(p.name for p in out.iterdir()) == ["index.json", "shard-00000.npz"]
