"""``python -m export.migrate DIR``: rewrite a models folder's manifest in the current format (graphs untouched).

Format 1 manifests (feature constants repeated at the top level) are read through
`cbp_prio.manifest.upgrade_v1`, which refuses one whose repeated constants disagree, and written back
in format `cbp_prio.manifest.MODEL_FORMAT_VERSION`. The graphs' bytes and sha256 are not changed;
the result is checked by loading the folder with `cbp_prio.runtime.Predictor.load`.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from cbp_prio.io_utils import write_json_atomic
from cbp_prio.manifest import MANIFEST_FILE, Manifest, read_manifest


def migrate(models_dir: str | Path) -> Manifest:
    """Rewrite ``models_dir/manifest.json`` in the current format and check that the folder loads.

    Args:
        models_dir: the models folder.

    Returns:
        The manifest written.

    Raises:
        ModelFileError: the old manifest is malformed, or the folder does not load afterwards.
    """
    from cbp_prio.runtime import Predictor

    root = Path(models_dir)
    manifest = read_manifest(root)
    write_json_atomic(root / MANIFEST_FILE, manifest.to_dict())
    Predictor.load(root, warm_up=True)
    return manifest


def main(argv: Sequence[str] | None = None) -> int:
    """Migrate the folders given on the command line.

    Args:
        argv: arguments without the program name.

    Returns:
        Exit code 0.
    """
    parser = argparse.ArgumentParser(prog="python -m export.migrate", description=__doc__.splitlines()[0])
    parser.add_argument("models_dirs", nargs="+", help="models folders (each with manifest.json)")
    args = parser.parse_args(argv)
    for d in args.models_dirs:
        m = migrate(d)
        print(f"{Path(d) / MANIFEST_FILE}: format {m.format_version}, model_version {m.model_version}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
