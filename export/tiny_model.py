"""``python -m export.tiny_model --out tests/data``: the tiny random models and golden outputs the torch-free tests use.

Writes, reproducibly (fixed torch seed, fixed scenes):

- ``<out>/tiny_model/``: a random (untrained) CBP model, hidden `TINY_HIDDEN`, early fusion, agent
  cap `TINY_MAX_AGENTS`, exported and verified against torch like the shipped model (encoder and
  query-head graphs + manifest; no fused select graph, no checkpoint: the folder stays ~0.2 MB);
- ``<out>/tiny_variants/<name>/`` (`TINY_VARIANTS`): the same random model with other query fusions and
  fused select graphs of other options, each with its checkpoint, so that the torch tests need not export
  them (an export costs tens of CPU seconds); ``tests/export/test_tiny_variants.py`` checks every
  variant against what the current network code computes, so a stale one fails;
- ``<out>/golden/scene_<i>.npz`` (`cbp_prio.save_scene`) and ``<out>/golden/outputs.npz``: per scene
  the encoder output, the marginals of the first `GOLDEN_AGENTS` agents, their conditionals given
  the ego's top-6 modes, and the ``select`` ids and scores of every candidate, computed with
  `cbp_prio.runtime.Predictor` on the written graphs. The tests compare against them with
  `GOLDEN_ATOL` / `GOLDEN_MI_RTOL`.

Needs torch (the ``train`` extra); the tests that read the result need only numpy + onnxruntime.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from cbp_prio.config import FAST_KL_STRIDE, MI_REFERENCE, TOP_MODES, FeatureConfig
from cbp_prio.interactivity import DEFAULT_ESTIMATOR, DEFAULT_NUM_SAMPLES, mutual_information
from cbp_prio.io_utils import atomic_path
from cbp_prio.manifest import CHECKPOINT_FILE
from cbp_prio.runtime import Predictor
from cbp_prio.scene import Scene, save_scene
from cbp_prio.sources.synthetic import synthetic_scene

TINY_MAX_AGENTS: Final = 24
"""Agent cap of the tiny models' features (small, so tests can exceed it cheaply)."""
TINY_HIDDEN: Final = 16
GOLDEN_AGENTS: Final = 3
"""Agents (ego included) whose mixtures are stored per golden scene (keeps the files small)."""
TINY_SEED: Final = 0
"""torch seed of the random weights."""
TINY_EVAL: Final = {"conditional": {"wade6": 1.5}, "marginal": {"wade6": 1.7}, "scenes": 3}
"""The stand-in ``cbp-prio evaluate`` output stored in the tiny manifests (they are untrained)."""
GOLDEN_SCENES: Final = ((10, 3, 2), (6, 4, 0), (30, 5, 1))
"""(agents, seed, agents not valid now) of the golden scenes (the last exceeds the agent cap)."""
GOLDEN_BUDGET: Final = 4
GOLDEN_ATOL: Final = 1e-4
"""Absolute tolerance of graph outputs against the goldens (float32 across CPUs / onnxruntime builds)."""
GOLDEN_MI_RTOL: Final = 1e-3
"""Relative tolerance of MI scores against the goldens (seeded estimator; float32 inputs)."""
GOLDEN_MI_ATOL: Final = 1e-6


@dataclass(frozen=True)
class SelectGraphOptions:
    """The fused select graph's build options (`export.select_graph.add_to_models_dir`)."""

    top_modes: int = TOP_MODES
    kl_stride: int = FAST_KL_STRIDE
    mi_reference: str = MI_REFERENCE

    @property
    def tag(self) -> str:
        """A folder-name tag of the options."""
        return f"select-m{self.top_modes}-s{self.kl_stride}-{self.mi_reference}"


def variant_name(fusion: str, select: SelectGraphOptions | None) -> str:
    """The folder name of a tiny model variant: ``<fusion>-base`` or ``<fusion>-<select tag>``."""
    return f"{fusion}-{select.tag}" if select is not None else f"{fusion}-base"


TINY_VARIANTS: Final = (
    ("none", None),
    ("late", SelectGraphOptions()),
    ("late", SelectGraphOptions(top_modes=3, kl_stride=8)),
    ("early", SelectGraphOptions(kl_stride=2, mi_reference="query_mixture")),
)
"""(fusion, select options) of the committed variants under ``tests/data/tiny_variants`` (the early-fusion
model without and with the default select graph is exported by every test run instead)."""
TINY_VARIANTS_DIR: Final = "tiny_variants"


def tiny_config(fusion: str = "early") -> object:
    """The tiny model's experiment config.

    Args:
        fusion: the query fusion (`cbp_prio.model.config.Fusion` value).

    Returns:
        An `cbp_prio.model.config.ExperimentConfig`.
    """
    from cbp_prio.model.config import ExperimentConfig, Fusion, ModelConfig

    return ExperimentConfig(
        model=ModelConfig(hidden=TINY_HIDDEN, lstm_hidden=8, heads=2, encoder_blocks=1, fusion=Fusion(fusion)),
        features=FeatureConfig(max_agents=TINY_MAX_AGENTS),
    )


def write_tiny_model(
    out: Path, fusion: str, keep_checkpoint: bool = False, verify: bool = True, select_graph: bool = False
) -> Path:
    """Build, save and export one tiny random model.

    Args:
        out: the models folder to write (replaced).
        fusion: the query fusion.
        keep_checkpoint: keep ``model.pt`` in ``out`` (torch tests); the committed test models drop it.
        verify: run the export's onnxruntime-vs-torch verification.
        select_graph: also export the fused select graph (off: it would triple the committed model's size;
            `export.select_graph.add_to_models_dir` adds it where a test needs it).

    Returns:
        ``out``.
    """
    import torch

    from cbp_prio.model.train import build_model
    from export.onnx_export import export_model

    config = tiny_config(fusion)
    torch.manual_seed(TINY_SEED)
    model = build_model(config)  # type: ignore[arg-type]
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / CHECKPOINT_FILE
        torch.save(
            {
                "config": config.to_dict(),  # type: ignore[attr-defined]
                "model": model.state_dict(),
                "meta": {"steps": 0, "train_scenes": 0, "note": f"untrained test model (torch seed {TINY_SEED})"},
            },
            ckpt,
        )
        eval_json = Path(tmp) / "eval.json"
        eval_json.write_text(json.dumps(TINY_EVAL))
        if out.exists():
            shutil.rmtree(out)
        export_model(
            ckpt, out, eval_json=eval_json, verify=verify, model_version=f"tiny-{fusion}", select_graph=select_graph
        )
    if not keep_checkpoint:
        (out / CHECKPOINT_FILE).unlink(missing_ok=True)
    return out


def golden_scenes() -> list[Scene]:
    """The golden scenes (`GOLDEN_SCENES`).

    Returns:
        The scenes.
    """
    return [synthetic_scene(a, seed=s, num_invalid=n) for a, s, n in GOLDEN_SCENES]


def golden_outputs(predictor: Predictor, scene: Scene) -> dict[str, np.ndarray]:
    """The outputs the golden test compares, for one scene.

    Args:
        predictor: the tiny model.
        scene: a golden scene.

    Returns:
        name -> array: ``agent_emb`` (1, A, D); ``marginal_<field>`` (n, ...) of the first
        n = min(`GOLDEN_AGENTS`, A) agents; ``cond_<field>`` (6, n - 1, ...) of agents 1..n-1 given the
        ego's top-6 modes; ``mode_weights`` (6,); ``select_ids`` (B,) of
        ``select(scene, GOLDEN_BUDGET)`` with the default config (regenerated 2026-12-18 when the default MI
        became the query mixture at KL stride 4; the other arrays are the original machine's);
        ``score_ids`` / ``scores`` (A - 1,): the reference MI of every candidate (`cbp_prio.interactivity`
        defaults, seed 0, the ego's top-6 modes of its all-agents marginal, the marginal head as the
        reference), whatever estimator ``select`` defaults to.
    """
    from cbp_prio.selection import select

    enc = predictor.encode(scene)
    n = min(GOLDEN_AGENTS, enc.num_agents)
    marginal = predictor.marginal(enc, np.arange(n))
    modes = predictor.mode_queries(enc, marginal=marginal[0])
    cond = predictor.conditional(enc, 0, modes.xy, np.arange(1, n))
    sel = select(scene, GOLDEN_BUDGET, predictor=predictor)
    cand = np.arange(1, enc.num_agents)
    ego = predictor.mode_queries(enc, marginal=predictor.marginal(enc)[0])
    both = predictor.conditional_and_marginal(enc, 0, ego.xy, cand)
    mi = mutual_information(
        ego.weights, both.conditional, both.marginal, DEFAULT_NUM_SAMPLES, np.random.default_rng(0), DEFAULT_ESTIMATOR
    )
    by_id = dict(zip(enc.ids[cand].tolist(), mi.tolist(), strict=True))
    ids = np.array(sorted(by_id), dtype=np.int64)
    out: dict[str, np.ndarray] = {"agent_emb": enc.agent_emb, "mode_weights": modes.weights}
    for name, g in (("marginal", marginal), ("cond", cond)):
        out[f"{name}_logits"] = g.logits
        out[f"{name}_means"] = g.means
        out[f"{name}_log_sigmas"] = g.log_sigmas
        out[f"{name}_rho"] = g.rho
    out["select_ids"] = np.asarray(sel.selected_ids, dtype=np.int64)
    out["score_ids"] = ids
    out["scores"] = np.array([by_id[int(i)] for i in ids])
    return out


def write_golden(out: Path, models_dir: Path) -> Path:
    """Write the golden scenes and outputs of a models folder.

    Args:
        out: the golden folder (replaced).
        models_dir: the tiny model.

    Returns:
        ``out``.
    """
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    predictor = Predictor.load(models_dir)
    arrays: dict[str, np.ndarray] = {}
    for i, scene in enumerate(golden_scenes()):
        save_scene(scene, out / f"scene_{i}.npz")
        for k, v in golden_outputs(predictor, scene).items():
            arrays[f"{i}/{k}"] = v
    with atomic_path(out / "outputs.npz") as tmp:
        np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
    return out


def write_tiny_variant(out: Path, base: Path, select: SelectGraphOptions | None) -> Path:
    """One tiny model variant: a copy of a `write_tiny_model` folder plus its fused select graph, verified.

    Args:
        out: the models folder to write (replaced).
        base: a `write_tiny_model` folder of the variant's fusion, with its checkpoint.
        select: the fused select graph's options (None: the copy alone).

    Returns:
        ``out``.
    """
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(base, out)
    if select is not None:
        from export.select_graph import add_to_models_dir

        add_to_models_dir(out, top_modes=select.top_modes, kl_stride=select.kl_stride, mi_reference=select.mi_reference)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Write the tiny models and goldens.

    Args:
        argv: arguments without the program name.

    Returns:
        Exit code 0.
    """
    parser = argparse.ArgumentParser(prog="python -m export.tiny_model", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="tests/data", help="folder receiving tiny_model/, golden/ and tiny_variants/")
    parser.add_argument("--variants-only", action="store_true", help="rewrite only tiny_variants/")
    args = parser.parse_args(argv)
    root = Path(args.out)
    if not args.variants_only:
        tiny = write_tiny_model(root / "tiny_model", "early")
        write_golden(root / "golden", tiny)
    with tempfile.TemporaryDirectory() as tmp:
        bases: dict[str, Path] = {}
        for fusion, select in TINY_VARIANTS:
            if fusion not in bases:
                bases[fusion] = write_tiny_model(Path(tmp) / fusion, fusion, keep_checkpoint=True, verify=True)
            write_tiny_variant(root / TINY_VARIANTS_DIR / variant_name(fusion, select), bases[fusion], select)
    total = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    print(f"wrote {root}: {total / 1e3:.0f} kB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
