"""``python -m export --checkpoint CKPT [--out DIR]``: export, verify, write the manifest (default folder models/)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

_DEFAULT_AV2 = (
    Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "av2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
)


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser.

    Returns:
        The parser.
    """
    p = argparse.ArgumentParser(prog="python -m export", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True, help="model.pt (or a folder holding it)")
    p.add_argument(
        "--out", default="models", help="models folder to write (graphs, manifest, checkpoint copy; default: models/)"
    )
    p.add_argument("--eval-json", default=None, help="output of `cbp-prio evaluate --json` for the manifest")
    p.add_argument("--av2", default=str(_DEFAULT_AV2), help="AV2 scenario folder used in the verification")
    p.add_argument("--data", default=None, help="generated data folder; its first scenes join the verification")
    p.add_argument("--model-version", default=None, help="manifest model_version (default: from the checkpoint)")
    p.add_argument("--no-verify", action="store_true", help="skip the onnxruntime-vs-torch verification")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Export and verify; print one line per verification case.

    Args:
        argv: arguments without the program name.

    Returns:
        Exit code: 0 on success, 1 when verification fails.
    """
    args = build_parser().parse_args(argv)
    from export.onnx_export import export_model
    from export.onnx_graph import ExportVerificationError

    av2 = Path(args.av2) if args.av2 and Path(args.av2).is_dir() else None
    if av2 is None:
        print(f"note: AV2 folder {args.av2} not found; AV2 verification cases skipped", file=sys.stderr)
    try:
        manifest = export_model(
            args.checkpoint,
            args.out,
            eval_json=args.eval_json,
            av2_dir=av2,
            data_dir=args.data,
            model_version=args.model_version,
            verify=not args.no_verify,
        )
    except ExportVerificationError as e:
        print(f"EXPORT VERIFICATION FAILED: {e}", file=sys.stderr)
        return 1
    for case in manifest.verification.cases:
        d = case.diffs
        print(
            f"{case.name:32s} {dict(case.sizes)}  means {d['means']:.2e} m  logits {d['logits']:.2e}  "
            f"log_sigmas {d['log_sigmas']:.2e}  rho {d['rho']:.2e}  emb {d['agent_emb']:.2e}  "
            f"end to end {d['means_end_to_end']:.2e} m (float32 error vs float64: onnxruntime "
            f"{d['means_float32_error_onnxruntime']:.2e}, torch {d['means_float32_error_torch']:.2e})"
        )
    print(f"wrote {Path(args.out) / 'manifest.json'} (model_version {manifest.model_version})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
