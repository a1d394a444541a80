"""The committed tiny model variants (`export.tiny_model.TINY_VARIANTS`) are what the current code computes.

The torch tests take these folders instead of exporting them in every run (an export costs tens of CPU
seconds), so each must stay current: its weights are the seeded tiny model's, and its encoder, query-head
and fused select graphs give what the network code gives in torch now. A change of the network that
leaves a variant stale fails here; ``python -m export.tiny_model --variants-only`` rewrites them.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from export.testing import COMMITTED_VARIANTS, committed_variant  # noqa: E402
from export.tiny_model import TINY_SEED, TINY_VARIANTS, SelectGraphOptions, tiny_config, variant_name  # noqa: E402

VARIANTS = [pytest.param(fusion, select, id=variant_name(fusion, select)) for fusion, select in TINY_VARIANTS]


def test_every_committed_folder_is_a_listed_variant() -> None:
    listed = {variant_name(fusion, select) for fusion, select in TINY_VARIANTS}
    assert {p.name for p in COMMITTED_VARIANTS.iterdir() if p.is_dir()} == listed


@pytest.mark.parametrize(("fusion", "select"), VARIANTS)
def test_variant_weights_are_the_seeded_tiny_model(fusion: str, select: SelectGraphOptions | None) -> None:
    from cbp_prio.model.checkpoint import load_model
    from cbp_prio.model.train import build_model

    folder = committed_variant(fusion, select)
    assert folder is not None
    model, config, _ = load_model(folder)  # also checks the manifest's checkpoint sha256
    assert config.to_dict() == tiny_config(fusion).to_dict()  # type: ignore[attr-defined]
    torch.manual_seed(TINY_SEED)
    fresh = build_model(config).state_dict()
    got = model.state_dict()
    assert fresh.keys() == got.keys()
    for name, value in fresh.items():
        assert torch.equal(value, got[name]), name


@pytest.mark.parametrize(("fusion", "select"), VARIANTS)
def test_variant_graphs_match_the_network_in_torch(fusion: str, select: SelectGraphOptions | None) -> None:
    """Encoder and query head through the export's own verification; the fused select graph output by output."""
    import onnxruntime as ort

    from cbp_prio.fast_select import SELECT_FILE, SELECT_OUTPUTS
    from cbp_prio.model.checkpoint import load_model
    from export.onnx_export import default_cases, verify_export
    from export.select_graph import SelectGraph, example_inputs

    folder = committed_variant(fusion, select)
    assert folder is not None
    model, _, _ = load_model(folder)
    model.eval()
    verify_export(model, folder, default_cases(model.features, None, None)[:3])
    if select is None:
        assert not (folder / SELECT_FILE).exists()
        return
    module = SelectGraph(model, select.top_modes, select.kl_stride, select.mi_reference).eval()
    inputs = example_inputs(model.features)
    with torch.no_grad():
        want = [t.numpy() for t in module(*inputs.values())]
    session = ort.InferenceSession(str(folder / SELECT_FILE), providers=["CPUExecutionProvider"])
    got = session.run(None, {k: v.numpy() for k, v in inputs.items()})
    assert len(got) == len(want) == len(SELECT_OUTPUTS)
    for name, g, w in zip(SELECT_OUTPUTS, got, want, strict=True):
        assert g.shape == w.shape, name
        if np.issubdtype(w.dtype, np.integer):
            assert np.array_equal(g, w), name
        else:
            np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-4, err_msg=name)
