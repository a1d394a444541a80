"""`export.select_flops`: matrix-product FLOPs of the fused select graph per module group."""

from __future__ import annotations

import pytest

pytest.importorskip("torch")
pytest.importorskip("onnx")


def test_decoder_flops_match_the_rows_the_fused_graph_decodes() -> None:
    """The decoders' count equals the hand count: two decoders, each a (D -> 2D -> out) MLP, over the rows of
    the three query-head calls (all-agent marginal A, conditionals top_modes x (A - 1), final S); groups sum to
    the total and the floor is the total at the best rate measured."""
    from cbp_prio.model.checkpoint import load_model
    from export.select_flops import select_flops
    from export.select_graph import SelectGraph
    from export.testing import cached_tiny_models

    models = cached_tiny_models("early")
    model, config, _ = load_model(models)
    a, s = 6, 2
    res = select_flops(models, agents=[a], budget=s)
    case = res["cases"][str(a)]
    d = config.model.hidden
    out = config.model.num_modes * (1 + model.n_mean + model.n_sigma + model.n_lags)
    rows = a + SelectGraph(model).top_modes * (a - 1) + s
    want = 2 * rows * 2 * (d * 2 * d + 2 * d * out) / 1e6
    assert case["mflop"]["decoders (first + refined)"] == pytest.approx(want, rel=1e-9)
    parts = sum(v for k, v in case["mflop"].items() if k != "total")
    assert parts == pytest.approx(case["mflop"]["total"], rel=1e-9) and case["mflop"]["other"] >= 0.0
    best = max(case["gflops_decoder_shape"], *res["gflops"].values())
    assert case["floor_ms"] == pytest.approx(case["mflop"]["total"] / best, rel=1e-9) and case["floor_ms"] > 0
