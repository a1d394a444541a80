"""The paper's Results redone on our data: ``cbp-prio report`` (the page) and ``cbp-prio mine`` (ranked pairs).

- `cbp_prio.report.stats`: Spearman correlation and percentile-binned statistics (numpy only).
- `cbp_prio.report.pairs`: the per-(scene, query, target) scoring shared by both commands
  (MI, KL given the ground-truth query, wADE marginal vs conditional, the traffic-light rule).
- `cbp_prio.report.pruning`: the agent-pruning experiment (paper Fig. 4).
- `cbp_prio.report.figures`: the figures (matplotlib, Agg canvas, no pyplot).
- `cbp_prio.report.page`: the Markdown page and the targets.

Everything runs on the ONNX runtime (`cbp_prio.runtime.Predictor`), never torch.
"""
