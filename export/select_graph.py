"""The fused select graph: encoder -> ego marginal -> top ego modes -> conditionals -> MI -> final, in ONE graph.

``cbp_select.onnx`` is a third graph of a models folder, exported from the same `CBPModel` as the
encoder and the query head and listed in the manifest as ``graphs.select``. It computes in one
onnxruntime ``run`` what `cbp_prio.select` (strategy ``"mi"``) otherwise does in four graph calls
with numpy in between:

1. ``agent_emb = encode(scene tensors)``;
2. the marginal of every agent (Q = 1, N = A); the ego's (agent 0) ``top_modes`` most likely modes
   become the queries, weighted by their renormalised probabilities (softmax of their logits);
3. one query-head call over the candidates 1..A-1 with the ``top_modes`` rows conditioned on the ego
   following each mode (same predicted set, as in `select`), plus, for the ``"marginal"`` reference,
   a marginal row 0;
4. ``MI_n = sum_q w_q KL[p(S^n | s_q) || p_ref(S^n)]`` with ``p_ref`` the graph's ``mi_reference``
   (`cbp_prio.selection.SelectionConfig`): the query mixture ``sum_q w_q p(S^n | s_q)`` (default;
   `variational_kl_to_mixture`) or the marginal row (`variational_kl_to_row`). The KL is in closed
   form: the Hershey & Olsen (2007) variational approximation of `cbp_prio.interactivity` (estimator
   ``"variational"``), written here in torch with the same quadratic-form arithmetic, over every
   ``kl_stride``-th future step (`cbp_prio.interactivity.kl_step_indices`; 1: all F steps); the
   conditionals are decoded only at those steps (`CBPModel.query_head`'s ``decode_steps``).
   Deterministic (no sampling); measured against the reference estimator (``stratified_cv``, all
   40 steps) in docs/runtime.md;
5. the candidates ranked by MI (``order``, TopK) and the marginal of the ``S`` best predicted with
   only them in the predicted set (``S`` = length of the ``select_slots`` input, 1 <= S <= A - 1).

Inputs: `cbp_prio.features.ENCODER_INPUTS`, ``agent_speed`` (1, A) and ``select_slots`` (1, S)
(only its length is read). Outputs (`SELECT_OUTPUTS`): ``agent_emb`` (1, A, D), the marginal of
all agents ``marginal_*`` (1, 1, A, ...), ``scores`` (1, C) MI in nats of candidates 1..A-1,
``order`` (1, S) int64 candidate positions best first and the final marginal ``final_*``
(1, 1, S, ...). Everything in the ego frame. Dynamic axes A (>= 2), L (>= 0) and S.

`export_select_graph` writes the graph into an existing models folder (atomically) and returns its
manifest entry; `verify_select_graph` compares it with the folder's two graphs plus the numpy
estimator and fails on a difference above the export's tolerance.

Shapes: A agents (ego first), C = A - 1 candidates, Q conditional queries, N targets, K modes,
F future steps, D = 5F quadratic features, S final slots.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import onnx
import torch
from torch import Tensor, nn

from cbp_prio.config import FAST_KL_STRIDE, MI_REFERENCE, TOP_MODES, FeatureConfig
from cbp_prio.fast_select import (
    KL_NAME,
    METADATA_KL,
    METADATA_KL_STRIDE,
    METADATA_MI_REFERENCE,
    METADATA_MODEL_VERSION,
    METADATA_TOP_MODES,
    SELECT_EXTRA_INPUTS,
    SELECT_FILE,
    SELECT_KEY,
    SELECT_OUTPUTS,
)
from cbp_prio.features import ENCODER_INPUTS, build_features, stack_features
from cbp_prio.gmm import LOG_2PI
from cbp_prio.interactivity import MI_REFERENCES, kl_step_indices
from cbp_prio.io_utils import sha256_bytes, write_bytes_atomic
from cbp_prio.manifest import GraphSpec
from cbp_prio.model.network import CBPModel
from export.onnx_graph import MAX_DIM, MEANS_TOLERANCE_M, ExportVerificationError, export_graph, io_spec

EXAMPLE_SIZES: Final = {"A": 7, "L": 5, "S": 3}
"""Example sizes the select graph is traced with (pairwise different, so no axis is frozen)."""
SCORE_RTOL: Final = 2e-3
"""Relative part of the MI tolerance of `verify_select_graph`: |graph - numpy| <= RTOL |numpy| + ATOL."""
SCORE_ATOL_NATS: Final = 5e-4
"""Absolute part [nats]: float32 rounding of the closed form (the numpy estimator in float32 is off its
float64 value by ~1e-4 nats on 64 agents; the graph likewise), far below the score gaps that rank."""


# ---------------------------------------------------------------------- closed-form KL
@dataclass(frozen=True)
class _Quadratic:
    """A mixture batch as quadratic forms: ``log f_k(x) = c_k - phi(x) . W_k`` (see `cbp_prio.interactivity`)."""

    log_w: Tensor  # (..., K)
    mx: Tensor  # (..., K, F) centred means
    my: Tensor
    sx: Tensor  # Cholesky factor [[sx, 0], [rho sy, sqrt(1 - rho^2) sy]]
    rsy: Tensor
    qsy: Tensor
    neg_entropy: Tensor  # (..., K)
    W: Tensor  # (..., K, 5F)
    c: Tensor  # (..., K)


def _quadratic(logits: Tensor, means: Tensor, log_sigmas: Tensor, rho: Tensor, centre: Tensor) -> _Quadratic:
    """The torch twin of ``cbp_prio.interactivity._prepare`` (same features, same order).

    Args:
        logits: (..., K).
        means: (..., K, F, 2).
        log_sigmas: (..., K, F, 2).
        rho: (..., K, F).
        centre: (..., 1, F, 2) subtracted from the means (broadcasts over K).

    Returns:
        The quadratic form.
    """
    steps = rho.shape[-1]
    mx = means[..., 0] - centre[..., 0]
    my = means[..., 1] - centre[..., 1]
    sx = torch.exp(log_sigmas[..., 0])
    sy = torch.exp(log_sigmas[..., 1])
    root = torch.sqrt(1.0 - rho * rho)
    qsy = root * sy
    rsy = rho * sy
    sa = 1.0 / (sx * root)  # sqrt of the precision diagonal a
    sb = 1.0 / qsy  # sqrt of b
    e = sa * sb * rho  # minus the precision's off-diagonal
    a = sa * sa
    b = sb * sb
    g = a * mx - e * my
    h = b * my - e * mx
    half_log_det = log_sigmas.sum(dim=(-1, -2)) + torch.log(root).sum(dim=-1)
    quad_mean = (g * mx).sum(dim=-1) + (h * my).sum(dim=-1)
    c = -steps * LOG_2PI - half_log_det - 0.5 * quad_mean
    w = torch.cat([0.5 * a, 0.5 * b, e, g, h], dim=-1)
    return _Quadratic(
        log_w=torch.log_softmax(logits, dim=-1),
        mx=mx,
        my=my,
        sx=sx,
        rsy=rsy,
        qsy=qsy,
        neg_entropy=-(steps * (LOG_2PI + 1.0) + half_log_det),
        W=w,
        c=c,
    )


def _logsumexp(x: Tensor, dim: int = -1) -> Tensor:
    """``log sum exp`` over ``dim`` as max + exp + sum + log (the twin of `cbp_prio.gmm.logsumexp`).

    Exported as six elementwise/reduce nodes instead of ``ReduceLogSumExp``, which onnxruntime's CPU
    kernel runs about 3x slower on the (N, QK, QK) mixture tensor (0.46 vs 0.14 ms, A = 64, one thread).
    Every row here has a finite entry (the component itself), so the max is finite.
    """
    top = x.amax(dim=dim, keepdim=True)
    return torch.log(torch.exp(x - top).sum(dim=dim)) + top.squeeze(dim)


def _expected_features(p: _Quadratic) -> Tensor:
    """(..., K, 5F) ``E_{f_k}[phi(x)]``, phi = [x^2, y^2, -x y, -x, -y] (the twin of interactivity's)."""
    ex2 = p.mx * p.mx + p.sx * p.sx
    ey2 = p.my * p.my + p.rsy * p.rsy + p.qsy * p.qsy
    exy = -(p.mx * p.my) - p.sx * p.rsy
    return torch.cat([ex2, ey2, exy, -p.mx, -p.my], dim=-1)


def variational_kl_to_row(rows: tuple[Tensor, Tensor, Tensor, Tensor], base: int = 0) -> Tensor:
    """Closed-form variational KL of every row of a mixture batch from one row (Hershey & Olsen 2007).

    ``KL[rows[r, n] || rows[base, n]]`` for all r, n: the estimate of
    ``cbp_prio.interactivity.kl_matrix(..., estimator="variational")``, centred on the base row's
    mean trajectory per target as there. All rows are prepared in one pass (the base row's
    quadratic form is a slice of it), so the query head's (1 + Q)-row output is used as it comes.

    Args:
        rows: (logits (R, N, K), means (R, N, K, F, 2), log_sigmas (R, N, K, F, 2), rho (R, N, K, F)).
        base: the row compared against (its own KL is 0 up to rounding).

    Returns:
        (R, N) estimates [nats].
    """
    probs = torch.softmax(rows[0][base], dim=-1)  # (N, K)
    centre = (probs[..., None, None] * rows[1][base]).sum(dim=-3)[:, None]  # (N, 1, F, 2)
    pp = _quadratic(*rows, centre=centre)
    ef = _expected_features(pp)  # (R, N, K, D)
    neg_h = pp.neg_entropy[..., None]
    kl_pp = neg_h - (pp.c[..., None, :] - torch.matmul(ef, pp.W.transpose(-1, -2)))  # (R, N, K, K)
    kl_pq = neg_h - (pp.c[base][None, :, None, :] - torch.matmul(ef, pp.W[base].transpose(-1, -2)[None]))
    num = _logsumexp(pp.log_w[..., None, :] - kl_pp, dim=-1)
    den = _logsumexp(pp.log_w[base][None, :, None, :] - kl_pq, dim=-1)
    return (torch.exp(pp.log_w) * (num - den)).sum(dim=-1)


def variational_kl_to_mixture(rows: tuple[Tensor, Tensor, Tensor, Tensor], weights: Tensor) -> Tensor:
    """Closed-form variational KL of every query row from the rows' mixture ``sum_q w_q p_q``, per target.

    ``KL[p_q(S^n) || sum_j w_j p_j(S^n)]`` for all q, n: the estimate of
    ``cbp_prio.interactivity.kl_matrix(rows, query_mixture(weights, rows), estimator="variational")``
    (the reference ``SelectionConfig(mi_reference="query_mixture")``), centred on the mixture's mean
    trajectory per target. The mixture's Q K components are the rows' own, so one prepared batch
    gives every component-pair KL: one (Q K, D) @ (D, Q K) product per target.

    Args:
        rows: (logits (Q, N, K), means (Q, N, K, F, 2), log_sigmas (Q, N, K, F, 2), rho (Q, N, K, F)).
        weights: (Q,) query weights (summing to 1).

    Returns:
        (Q, N) estimates [nats].
    """
    Q, N, K = rows[0].shape
    probs = torch.softmax(rows[0], dim=-1)  # (Q, N, K)
    mix_w = weights[:, None, None] * probs  # (Q, N, K) mixture weight of component (q, k)
    centre = (mix_w[..., None, None] * rows[1]).sum(dim=(0, 2))[:, None]  # (N, 1, F, 2)
    pp = _quadratic(*rows, centre=centre)
    ef = _expected_features(pp)  # (Q, N, K, D)
    neg_h = pp.neg_entropy[..., None]  # (Q, N, K, 1)
    kl_pp = neg_h - (pp.c[..., None, :] - torch.matmul(ef, pp.W.transpose(-1, -2)))  # (Q, N, K, K)
    num = _logsumexp(pp.log_w[..., None, :] - kl_pp, dim=-1)  # (Q, N, K)
    D = ef.shape[-1]
    ef_n = ef.permute(1, 0, 2, 3).reshape(N, Q * K, D)
    w_n = pp.W.permute(1, 0, 2, 3).reshape(N, Q * K, D)
    c_n = pp.c.permute(1, 0, 2).reshape(N, 1, Q * K)
    cross = torch.matmul(ef_n, w_n.transpose(-1, -2))  # (N, QK, QK): E_{f_a}[phi] . W_b
    log_mix = torch.log(mix_w).permute(1, 0, 2).reshape(N, 1, Q * K)
    neg_h_n = pp.neg_entropy.permute(1, 0, 2).reshape(N, Q * K, 1)
    den = _logsumexp(log_mix - (neg_h_n - (c_n - cross)), dim=-1)  # (N, QK)
    den = den.reshape(N, Q, K).permute(1, 0, 2)  # (Q, N, K)
    return (torch.exp(pp.log_w) * (num - den)).sum(dim=-1)


def variational_kl(
    p: tuple[Tensor, Tensor, Tensor, Tensor],
    q: tuple[Tensor, Tensor, Tensor, Tensor],
) -> Tensor:
    """Closed-form variational KL[p || q] between trajectory GMMs (`variational_kl_to_row` with q as row 0).

    Args:
        p: (logits (Q, N, K), means (Q, N, K, F, 2), log_sigmas (Q, N, K, F, 2), rho (Q, N, K, F)).
        q: the same arrays of batch (N,).

    Returns:
        (Q, N) estimates [nats].
    """
    rows = tuple(torch.cat([b[None], a], dim=0) for a, b in zip(p, q, strict=True))
    return variational_kl_to_row(rows, 0)[1:]  # type: ignore[arg-type]


# ---------------------------------------------------------------------- the graph
class SelectGraph(nn.Module):
    """The fused select computation of the module docstring, as one exportable module."""

    kl_steps: Tensor

    def __init__(
        self,
        model: CBPModel,
        top_modes: int = TOP_MODES,
        kl_stride: int = FAST_KL_STRIDE,
        mi_reference: str = MI_REFERENCE,
    ) -> None:
        """Wrap a model.

        Args:
            model: the trained network (eval mode).
            top_modes: ego modes used as conditional queries (capped at K).
            kl_stride: the KL uses every ``kl_stride``-th future step (1: all F).
            mi_reference: ``"marginal"`` (KL from the marginal row of the same call) or
                ``"query_mixture"`` (from the conditionals averaged over the queries; no marginal row).

        Raises:
            ValueError: ``kl_stride`` outside 1..F, or an unknown ``mi_reference``.
        """
        super().__init__()
        if mi_reference not in MI_REFERENCES:
            raise ValueError(f"mi_reference: expected one of {MI_REFERENCES}, got {mi_reference!r}")
        self.model = model
        self.top_modes = min(int(top_modes), int(model.config.num_modes))
        self.kl_stride = int(kl_stride)
        self.mi_reference = mi_reference
        steps = kl_step_indices(model.features.future_steps, self.kl_stride)
        self.register_buffer("kl_steps", torch.from_numpy(steps), persistent=False)

    def _head(
        self,
        emb: Tensor,
        agent_xy: Tensor,
        agent_heading: Tensor,
        agent_speed: Tensor,
        query_xy: Tensor,
        query_agent: Tensor,
        predict_index: Tensor,
        decode_steps: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        refined, _ = self.model.query_head(
            emb,
            agent_xy,
            agent_heading,
            agent_speed,
            query_xy,
            query_agent,
            predict_index,
            torch.ones_like(predict_index, dtype=emb.dtype),
            with_first=False,
            decode_steps=decode_steps,
        )
        return refined.logits, refined.means, refined.log_sigmas, refined.rho

    def forward(
        self,
        agent_history: Tensor,
        agent_history_valid: Tensor,
        agent_valid: Tensor,
        agent_xy: Tensor,
        agent_heading: Tensor,
        lane_points: Tensor,
        lane_valid: Tensor,
        agent_speed: Tensor,
        select_slots: Tensor,
    ) -> tuple[Tensor, ...]:
        """Run the fused selection (see the module docstring).

        Args:
            agent_history: (1, A, H, AGENT_FEATURES); the other encoder inputs as in `CBPModel.encode`.
            agent_history_valid: (1, A, H).
            agent_valid: (1, A).
            agent_xy: (1, A, 2) ego frame [m].
            agent_heading: (1, A) [rad].
            lane_points: (1, L, P, LANE_FEATURES).
            lane_valid: (1, L, P).
            agent_speed: (1, A) [m/s].
            select_slots: (1, S); S agents get the final marginal (1 <= S <= A - 1).

        Returns:
            The `SELECT_OUTPUTS` tensors, in that order.
        """
        emb = self.model.encode(
            agent_history, agent_history_valid, agent_valid, agent_xy, agent_heading, lane_points, lane_valid
        )
        A = agent_xy.shape[1]
        F = self.model.features.future_steps
        every = torch.arange(A, dtype=torch.int64)[None]  # (1, A)
        marg = self._head(
            emb,
            agent_xy,
            agent_heading,
            agent_speed,
            torch.zeros(1, 1, F, 2, dtype=emb.dtype),
            torch.full((1, 1), -1, dtype=torch.int64),
            every,
        )
        ego_logits = marg[0][0, 0, 0]  # (K,)
        top_logits, top_idx = torch.topk(ego_logits, self.top_modes)
        weights = torch.softmax(top_logits, dim=-1)  # (Q,) renormalised probabilities
        modes = marg[1][0, 0, 0].index_select(0, top_idx)  # (Q, F, 2)
        query_xy = torch.cat([torch.zeros(1, F, 2, dtype=emb.dtype), modes], dim=0)[None]
        query_agent = torch.cat(
            [torch.full((1,), -1, dtype=torch.int64), torch.zeros(self.top_modes, dtype=torch.int64)]
        )[None]
        candidates = every[:, 1:]  # (1, C)
        steps = self.kl_steps if self.kl_stride > 1 else None
        if self.mi_reference == "query_mixture":  # the queries' rows only: their mixture is the reference
            out = self._head(
                emb, agent_xy, agent_heading, agent_speed, query_xy[:, 1:], query_agent[:, 1:], candidates, steps
            )
            kl = variational_kl_to_mixture(tuple(t[0] for t in out), weights)  # type: ignore[arg-type]  # (Q, C)
            scores = torch.matmul(weights[None], kl)  # (1, C)
        else:
            out = self._head(emb, agent_xy, agent_heading, agent_speed, query_xy, query_agent, candidates, steps)
            kl = variational_kl_to_row(tuple(t[0] for t in out), 0)  # type: ignore[arg-type]  # (1 + Q, C)
            scores = torch.matmul(torch.cat([torch.zeros(1, dtype=weights.dtype), weights])[None], kl)  # (1, C)
        _, order = torch.topk(scores, select_slots.shape[1], dim=1)  # (1, S)
        final = self._head(emb, agent_xy, agent_heading, agent_speed, query_xy[:, :1], query_agent[:, :1], order + 1)
        return (emb, *marg, scores, order, *final)


# ---------------------------------------------------------------------- export + verification
def example_inputs(features: FeatureConfig) -> dict[str, Tensor]:
    """The fused graph's inputs on a small synthetic scene (`EXAMPLE_SIZES`): what the export traces with.

    Args:
        features: the model's feature config.

    Returns:
        ``(*ENCODER_INPUTS, *SELECT_EXTRA_INPUTS)`` name -> tensor (batch 1).
    """
    from cbp_prio.sources.synthetic import synthetic_scene

    A, L, S = EXAMPLE_SIZES["A"], EXAMPLE_SIZES["L"], EXAMPLE_SIZES["S"]
    feats = build_features(synthetic_scene(A, num_lanes=L, seed=1, config=features), features)
    arrays = stack_features([feats], num_agents=A, num_lanes=L)
    inputs = {k: torch.from_numpy(arrays[k]) for k in (*ENCODER_INPUTS, "agent_speed")}
    inputs["select_slots"] = torch.ones(1, S)
    return inputs


def _dynamic_axes(inputs: Sequence[str]) -> dict[str, str]:
    """Input name -> name of its dynamic axis 1 (A agents, L lanes, S final slots)."""
    axes = {name: "L" if name.startswith("lane_") else "A" for name in inputs}
    axes["select_slots"] = "S"
    return axes


def build_select_proto(
    model: CBPModel,
    model_version: str,
    top_modes: int = TOP_MODES,
    kl_stride: int = FAST_KL_STRIDE,
    mi_reference: str = MI_REFERENCE,
) -> onnx.ModelProto:
    """Export `SelectGraph` of a model to ONNX (torch dynamo exporter, the export's opset).

    The graph's ``metadata_props`` record ``top_modes``, the KL estimator, its step stride, the MI
    reference and the model version.

    Args:
        model: the network (eval mode).
        model_version: the models folder's model version.
        top_modes: ego modes used as conditional queries.
        kl_stride: the KL's step stride.
        mi_reference: the MI's reference distribution (`SelectGraph`).

    Returns:
        The ONNX model, inputs ``(*ENCODER_INPUTS, *SELECT_EXTRA_INPUTS)``, outputs `SELECT_OUTPUTS`.
    """
    module = SelectGraph(model, top_modes, kl_stride, mi_reference).eval()
    inputs = example_inputs(model.features)
    axes = _dynamic_axes(list(inputs))
    Dim = torch.export.Dim
    dims = {"A": Dim("A", min=2, max=MAX_DIM), "L": Dim("L", min=0, max=MAX_DIM), "S": Dim("S", min=1, max=MAX_DIM)}
    assert tuple(inputs) == (*ENCODER_INPUTS, *SELECT_EXTRA_INPUTS)
    proto = export_graph(module, inputs, dims, axes, SELECT_OUTPUTS)
    for key, value in (
        (METADATA_TOP_MODES, str(module.top_modes)),
        (METADATA_KL, KL_NAME),
        (METADATA_KL_STRIDE, str(module.kl_stride)),
        (METADATA_MI_REFERENCE, module.mi_reference),
        (METADATA_MODEL_VERSION, model_version),
    ):
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    return proto


def export_select_graph(
    model: CBPModel,
    out_dir: str | Path,
    model_version: str,
    top_modes: int = TOP_MODES,
    kl_stride: int = FAST_KL_STRIDE,
    mi_reference: str = MI_REFERENCE,
) -> dict[str, Any]:
    """Write ``cbp_select.onnx`` into a models folder (atomically) and return its manifest entry.

    Args:
        model: the network the folder's other graphs come from (eval mode).
        out_dir: the models folder.
        model_version: the folder's model version (recorded in the graph's metadata).
        top_modes: ego modes used as conditional queries.
        kl_stride: the KL's step stride.
        mi_reference: the MI's reference distribution (`SelectGraph`).

    Returns:
        The ``manifest["graphs"]["select"]`` object: file, sha256, bytes, inputs, outputs.
    """
    proto = build_select_proto(model, model_version, top_modes, kl_stride, mi_reference)
    data = proto.SerializeToString()
    write_bytes_atomic(Path(out_dir) / SELECT_FILE, data)
    inputs, outputs = io_spec(proto)
    return GraphSpec(SELECT_FILE, sha256_bytes(data), len(data), inputs, outputs).to_dict()


@dataclass(frozen=True)
class SelectCheck:
    """Differences of the fused graph from the two-graph path on one scene.

    Attributes:
        name: the case.
        agents: A.
        score_rel: max |graph - numpy| / (|numpy| + 1e-2) of the MI scores (numpy in float64).
        score_excess_nats: max of |graph - numpy| - `SCORE_RTOL` |numpy| (must be <= `SCORE_ATOL_NATS`).
        final_means_m: max |means| difference of the final marginal [m].
        marginal_means_m: max |means| difference of the all-agent marginal [m].
        same_order: the graph's top-S candidates equal the numpy ranking of the numpy scores.
    """

    name: str
    agents: int
    score_rel: float
    score_excess_nats: float
    final_means_m: float
    marginal_means_m: float
    same_order: bool


def verify_select_graph(
    predictor: Any, fused: Any, scenes: Sequence[tuple[str, Any]], slots: int = 8
) -> list[SelectCheck]:
    """Compare a fused graph with the two-graph path of the same model and the numpy variational estimator.

    Args:
        predictor: `cbp_prio.runtime.Predictor` of the models folder (encoder + query head).
        fused: `cbp_prio.fast_select.FusedSelect` to check (its ``kl_stride`` is the numpy side's too).
        scenes: (name, `cbp_prio.Scene`) cases with at least 2 kept agents.
        slots: final slots S (capped at A - 1).

    Returns:
        One check per scene.

    Raises:
        ExportVerificationError: final or marginal means differ by more than the export's tolerance,
            or a score differs by more than ``SCORE_RTOL |numpy| + SCORE_ATOL_NATS`` from the numpy
            estimate in float64, or an output is not finite.
    """
    from cbp_prio.interactivity import mutual_information, query_mixture

    pred = predictor
    checks = []
    for name, scene in scenes:
        enc = pred.encode(scene)
        A = enc.num_agents
        S = min(slots, A - 1)
        res = fused.run(enc.inputs, S)
        arrays = {"agent_emb": res.agent_emb, "scores": res.scores, "marginal": res.marginal.means}
        arrays.update(final=res.final.means, final_log_sigmas=res.final.log_sigmas, final_rho=res.final.rho)
        for key, value in arrays.items():
            if not np.isfinite(value).all():
                raise ExportVerificationError(f"select graph, case {name}: output {key} is not finite")
        marg = pred.marginal(enc)  # (A,): every agent predicted, as select does
        queries = pred.mode_queries(enc, 0, fused.top_modes, marginal=marg[0])
        cand = np.arange(1, A, dtype=np.int64)
        out = pred.conditional_and_marginal(enc, 0, queries.xy, cand)
        steps = kl_step_indices(out.conditional.num_steps, fused.kl_stride)
        cond = _float64(out.conditional.at_steps(steps))
        reference = query_mixture(queries.weights, cond) if fused.mi_reference == "query_mixture" else (
            _float64(out.marginal.at_steps(steps)))
        mi = mutual_information(queries.weights, cond, reference, estimator="variational")
        order = np.argsort(-mi, kind="stable")[:S]
        final = pred.marginal(enc, cand[res.order])
        check = SelectCheck(
            name=name,
            agents=A,
            score_rel=float(np.max(np.abs(res.scores - mi) / (np.abs(mi) + 1e-2))),
            score_excess_nats=float(np.max(np.abs(res.scores - mi) - SCORE_RTOL * np.abs(mi))),
            final_means_m=float(np.abs(res.final.means - final.means).max()),
            marginal_means_m=float(np.abs(res.marginal.means - marg.means).max()),
            same_order=bool(set(order.tolist()) == set(res.order.tolist())),
        )
        checks.append(check)
        if not (check.final_means_m <= MEANS_TOLERANCE_M and check.marginal_means_m <= MEANS_TOLERANCE_M):
            raise ExportVerificationError(f"select graph, case {name}: means differ from the query head: {check}")
        if not check.score_excess_nats <= SCORE_ATOL_NATS:
            raise ExportVerificationError(
                f"select graph, case {name}: MI differs from the numpy variational estimate: {check}"
            )
    return checks


def _float64(gmm: Any) -> Any:
    from cbp_prio.gmm import TrajectoryGMM

    return TrajectoryGMM(*(np.asarray(a, np.float64) for a in (gmm.logits, gmm.means, gmm.log_sigmas, gmm.rho)))


def default_select_cases(
    features: FeatureConfig, data_dir: Path | None = None, data_scenes: int = 4
) -> list[tuple[str, Any]]:
    """Scenes `verify_select_graph` runs on: generated scenes of 2 to 128 agents, plus data scenes.

    Args:
        features: the model's features (H, F, dt of the generated scenes).
        data_dir: a generated data folder whose first ``data_scenes`` scenes are added (None: none).
        data_scenes: how many.

    Returns:
        (name, scene) pairs.
    """
    from itertools import islice

    from cbp_prio.sources.synthetic import synthetic_scene

    cases: list[tuple[str, Any]] = [
        (f"generated_{a}_agents", synthetic_scene(a, seed=20 + a, config=features)) for a in (2, 3, 16, 64)
    ]
    cases.append(("generated_no_lanes", synthetic_scene(12, num_lanes=0, seed=5, config=features)))
    cases.append(
        (f"generated_{features.max_agents}_agents", synthetic_scene(features.max_agents, seed=6, config=features))
    )
    if data_dir is not None and (data_dir / "index.json").is_file():
        from cbp_prio.sources.shards import iter_scenes

        for i, scene in enumerate(islice(iter_scenes(data_dir), data_scenes)):
            cases.append((f"data_{i}", scene))
    return cases


def add_to_models_dir(
    models_dir: str | Path,
    data_dir: str | Path | None = None,
    model: CBPModel | None = None,
    verify: bool = True,
    top_modes: int = TOP_MODES,
    kl_stride: int = FAST_KL_STRIDE,
    mi_reference: str = MI_REFERENCE,
) -> list[SelectCheck]:
    """Export the fused graph of a models folder's model, verify it, then list it in the manifest.

    The manifest is rewritten (atomically, other fields kept) only after the verification passed.

    Args:
        models_dir: a models folder with the two graphs and ``manifest.json`` (and ``model.pt``
            unless ``model`` is given).
        data_dir: optional generated data folder for extra verification scenes.
        model: the network the folder was exported from (default: load ``model.pt`` of the folder).
        verify: compare with the two-graph path (`verify_select_graph`) before listing the graph.
        top_modes: ego modes used as conditional queries.
        kl_stride: the KL's step stride (`SelectionConfig.kl_stride` must match for `select` to use it).
        mi_reference: the MI's reference (`SelectionConfig.mi_reference` must match too).

    Returns:
        The verification checks (empty without ``verify``).

    Raises:
        ExportVerificationError: the graph disagrees with the two-graph path (manifest untouched).
    """
    import json

    import onnxruntime as ort

    from cbp_prio.fast_select import FusedSelect
    from cbp_prio.io_utils import write_json_atomic
    from cbp_prio.model.checkpoint import load_model
    from cbp_prio.runtime import Predictor

    root = Path(models_dir)
    manifest_path = root / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    if model is None:
        model, _, _ = load_model(root / "model.pt")
    model.eval()
    if manifest["graphs"].pop(SELECT_KEY, None) is not None:  # unlist the old graph before replacing its file
        write_json_atomic(manifest_path, manifest)
    entry = export_select_graph(model, root, str(manifest["model_version"]), top_modes, kl_stride, mi_reference)
    checks: list[SelectCheck] = []
    if verify:
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.log_severity_level = 3
        session = ort.InferenceSession(str(root / SELECT_FILE), options, providers=["CPUExecutionProvider"])
        cases = default_select_cases(model.features, Path(data_dir) if data_dir else None)
        checks = verify_select_graph(Predictor.load(root, threads=1), FusedSelect.from_session(session), cases)
    manifest["graphs"][SELECT_KEY] = entry
    write_json_atomic(manifest_path, manifest)
    return checks


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m export.select_graph --models DIR [--data DATA]``: add the fused select graph to a models folder.

    Args:
        argv: arguments without the program name.

    Returns:
        Exit code: 0 on success, 1 when the verification fails.
    """
    import argparse
    import sys

    parser = argparse.ArgumentParser(prog="python -m export.select_graph", description=main.__doc__)
    parser.add_argument("--models", required=True, help="models folder (model.pt + the two graphs + manifest)")
    parser.add_argument("--data", default=None, help="generated data folder; its first scenes join the verification")
    parser.add_argument("--top-modes", type=int, default=TOP_MODES, help="ego modes used as conditional queries")
    parser.add_argument("--kl-stride", type=int, default=FAST_KL_STRIDE,
                        help="the KL uses every k-th future step (1: all; default: SelectionConfig's)")
    parser.add_argument("--mi-reference", choices=MI_REFERENCES, default=MI_REFERENCE,
                        help="the MI's reference (default: SelectionConfig's)")
    args = parser.parse_args(argv)
    if args.top_modes < 1 or args.kl_stride < 1:
        parser.error("--top-modes and --kl-stride must be >= 1")
    try:
        checks = add_to_models_dir(args.models, args.data, top_modes=args.top_modes, kl_stride=args.kl_stride,
                                   mi_reference=args.mi_reference)
    except ExportVerificationError as e:
        print(f"SELECT GRAPH VERIFICATION FAILED: {e}", file=sys.stderr)
        return 1
    for c in checks:
        print(
            f"{c.name:24s} A={c.agents:4d}  scores rel {c.score_rel:.1e} (excess {c.score_excess_nats:.1e} nats)  "
            f"final means {c.final_means_m:.1e} m  "
            f"marginal means {c.marginal_means_m:.1e} m  same top-S {c.same_order}"
        )
    print(f"wrote {Path(args.models) / SELECT_FILE} and graphs.{SELECT_KEY} in its manifest.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
