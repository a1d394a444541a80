"""The CBP network, split as deployment needs it: `CBPModel.encode` and `CBPModel.query_head`.

Shapes: B batch, A agents, H history steps, L lanes, P points per lane, Q queries, N predicted
agents, K modes, F future steps, D hidden width. All geometry is in the ego frame of
`cbp_prio.features` (metres); masks are float tensors (1 valid, 0 padding) so every op exports to
ONNX and stays finite: attention always has a valid null token, so a scene with no lanes or a fully
masked row still gives finite outputs.

Encoder (once per scene, no query): a VectorNet-like lane encoder (per-point MLP, max-pool per
polyline, twice), a 64-d LSTM over each agent's history states (ego-frame and agent-frame position,
velocity, heading cos/sin, type, size), then blocks of agent→lane and agent→agent attention.

Query head (batched over queries): per target agent, the query trajectory expressed in the target's
frame (with ``query_relative``, also per step the gap to the target's constant-velocity position and
the query's own deviation from constant velocity, both in the target's frame) plus the query agent's
embedding is encoded and added to the target's embedding (early
fusion; switched off when ``query_agent = -1``, the marginal query). A decoder emits K modes: mean
offsets in the target's frame as a constant-velocity prior plus a degree-10 polynomial (orthonormal
basis over the horizon), per-step log-sigmas and correlation as a low-degree polynomial, and one
logit per mode shared over time. One round of attention message passing between the predicted
agents (relative positions and headings as edge features) refines the embeddings and the decoder is
applied again (the paper's GNN refinement). Late fusion feeds the query only to that step.
Context agents (not in ``predict_index``) take part in the encoder's attention but are neither
decoded nor refined.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from cbp_prio.config import FeatureConfig
from cbp_prio.features import AGENT_FEATURES, LANE_FEATURES
from cbp_prio.model.config import Fusion, ModelConfig

_MASK_NEG = -1e4
QUERY_LAG_STEPS = 5
"""Steps between the lags of the query-progress term (1 s at 5 Hz)."""


@dataclass(frozen=True)
class GMMTensors:
    """Raw GMM parameters (ego frame).

    Attributes:
        logits: (B, Q, N, K).
        means: (B, Q, N, K, F, 2) [m].
        log_sigmas: (B, Q, N, K, F, 2) [log m].
        rho: (B, Q, N, K, F).
    """

    logits: Tensor
    means: Tensor
    log_sigmas: Tensor
    rho: Tensor


def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out))


def _rotation(heading: Tensor) -> tuple[Tensor, Tensor]:
    return torch.cos(heading), torch.sin(heading)


def _to_local(xy: Tensor, origin: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Express points (..., 2) in a frame at ``origin`` (..., 2) rotated by (cos, sin) (...)."""
    d = xy - origin
    x = d[..., 0] * cos + d[..., 1] * sin
    y = -d[..., 0] * sin + d[..., 1] * cos
    return torch.stack([x, y], dim=-1)


def _polynomial_basis(steps: int, degree: int, constant: bool) -> np.ndarray:
    """(steps, degree[+1]) orthonormal basis of polynomials in t = (f+1)/steps, scaled to unit RMS."""
    t = np.arange(1, steps + 1, dtype=np.float64) / steps
    powers = np.arange(0 if constant else 1, degree + 1)
    vander = t[:, None] ** powers[None, :]
    q, r = np.linalg.qr(vander)
    q = q * np.sign(np.diag(r))[None, :]
    return (q * math.sqrt(steps)).astype(np.float32)


def _rows_matmul(coeff: Tensor, basis_t: Tensor) -> Tensor:
    """(..., d) @ (d, F) -> (..., F): polynomial coefficients to steps as ONE GEMM over all rows.

    Same sums as ``einsum("fd,...d->...f")``; written with a 2-D right operand because onnxruntime
    runs ``basis @ coeff`` (batched (F, d) @ (d, 2) products) or the einsum as thousands of tiny
    GEMMs (3-4x slower for the query head at Q x N = 7 x 63).
    """
    return torch.matmul(coeff, basis_t)


def _progress_term(gains: Tensor, progress: Tensor) -> Tensor:
    """``sum_l g[b,q,n,k,l] p[b,q,f,l]`` -> (B, Q, N, K, F), as one batched matmul per (b, q)."""
    B, Q, N, K, L = gains.shape
    out = torch.matmul(gains.reshape(B, Q, N * K, L), progress.transpose(-1, -2))  # (B, Q, N*K, F)
    return out.reshape(B, Q, N, K, progress.shape[2])


class MaskedAttention(nn.Module):
    """Multi-head attention with a key mask, an always-valid null token and an optional logit bias."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = dim // heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)
        self.null_kv = nn.Parameter(torch.zeros(2 * dim))

    def forward(self, x: Tensor, ctx: Tensor, ctx_mask: Tensor, bias: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Attend from ``x`` to ``ctx``.

        Args:
            x: (B, M, D) queries.
            ctx: (B, C, D) keys/values.
            ctx_mask: (B, C) 1 where the key is valid.
            bias: optional (B, heads, M, C) logit bias.

        Returns:
            (B, M, D) output and (B, heads, M, C) attention weights over the real keys.
        """
        B, M, D = x.shape[0], x.shape[1], x.shape[2]
        h, d = self.heads, self.head_dim
        q = self.q(x).reshape(B, M, h, d).transpose(1, 2)
        kv = torch.cat([self.null_kv.expand(B, 1, 2 * D), self.kv(ctx)], dim=1)
        k, v = kv.reshape(B, -1, 2, h, d).permute(2, 0, 3, 1, 4).unbind(0)
        logits = torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(d)  # (B, h, M, 1 + C)
        if bias is not None:
            logits = torch.cat([logits[..., :1], logits[..., 1:] + bias], dim=-1)
        mask = torch.cat([torch.ones_like(x[:, :1, 0]), ctx_mask], dim=1)
        logits = logits + (1.0 - mask)[:, None, None, :] * _MASK_NEG
        weights = torch.softmax(logits, dim=-1)
        out = torch.matmul(weights, v).transpose(1, 2).reshape(B, M, D)
        return self.out(out), weights[..., 1:]


class AttentionBlock(nn.Module):
    """Pre-norm residual attention followed by a residual feed-forward layer."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm_x = nn.LayerNorm(dim)
        self.norm_ctx = nn.LayerNorm(dim)
        self.attn = MaskedAttention(dim, heads)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = _mlp(dim, 2 * dim, dim)

    def forward(self, x: Tensor, ctx: Tensor, ctx_mask: Tensor) -> Tensor:
        """x (B, M, D) attends to ctx (B, C, D) with ctx_mask (B, C); returns (B, M, D)."""
        a, _ = self.attn(self.norm_x(x), self.norm_ctx(ctx), ctx_mask)
        x = x + a
        return x + self.ff(self.norm_ff(x))


class LaneEncoder(nn.Module):
    """VectorNet-style polyline subgraph: per-point MLP, max-pool, concat, MLP, max-pool."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.point1 = _mlp(LANE_FEATURES, dim, dim)
        self.point2 = _mlp(2 * dim, dim, dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, lane_points: Tensor, lane_valid: Tensor) -> Tensor:
        """lane_points (B, L, P, LANE_FEATURES), lane_valid (B, L, P) → (B, L, D)."""
        neg = (1.0 - lane_valid)[..., None] * _MASK_NEG
        h = self.point1(lane_points)
        pooled = (h + neg).max(dim=2, keepdim=True).values
        h = self.point2(torch.cat([h, pooled.expand_as(h)], dim=-1))
        out = (h + neg).max(dim=2).values
        any_valid = lane_valid.max(dim=2).values[..., None]
        return self.norm(out * any_valid)


class CBPModel(nn.Module):
    """Conditional behaviour prediction network (see the module docstring)."""

    mean_basis: Tensor
    sigma_basis: Tensor
    time_s: Tensor
    summary_index: Tensor

    def __init__(self, config: ModelConfig, features: FeatureConfig) -> None:
        super().__init__()
        self.config = config
        self.features = features
        D = config.hidden
        F = features.future_steps
        K = config.num_modes
        self.pos_scale = features.position_scale_m
        self.vel_scale = features.velocity_scale_mps
        # history encoder
        self.history_in = _mlp(AGENT_FEATURES + 4, D, D)
        self.lstm = nn.LSTM(D, config.lstm_hidden, batch_first=True)
        self.agent_in = _mlp(config.lstm_hidden + 5, D, D)
        self.lane_encoder = LaneEncoder(D)
        self.lane_pos = nn.Linear(2, D)
        self.agent_lane = nn.ModuleList([AttentionBlock(D, config.heads) for _ in range(config.encoder_blocks)])
        self.agent_agent = nn.ModuleList([AttentionBlock(D, config.heads) for _ in range(config.encoder_blocks)])
        self.encoder_norm = nn.LayerNorm(D)
        # query encoder
        q_steps = len(range(config.query_stride - 1, F, config.query_stride))
        if config.fusion != Fusion.NONE:
            q_dim = (6 if config.query_relative else 2) * q_steps + 4 + D
            self.query_encoder = _mlp(q_dim, 2 * D, D)
        if config.fusion in (Fusion.EARLY, Fusion.EARLY_LATE):
            self.fuse = nn.Sequential(nn.LayerNorm(D), _mlp(D, 2 * D, D))
        # decoder
        self.register_buffer("mean_basis", torch.from_numpy(_polynomial_basis(F, config.poly_degree, False)))
        self.register_buffer("sigma_basis", torch.from_numpy(_polynomial_basis(F, config.sigma_degree, True)))
        self.register_buffer("time_s", torch.arange(1, F + 1, dtype=torch.float32) * features.dt_s)
        self.n_mean = config.poly_degree * 2
        self.n_sigma = (config.sigma_degree + 1) * 3
        self.n_lags = config.query_offset_lags if config.fusion != Fusion.NONE else 0
        out_dim = K * (1 + self.n_mean + self.n_sigma + self.n_lags)
        self.decoder1 = nn.Sequential(nn.LayerNorm(D), _mlp(D, 2 * D, out_dim))
        self.decoder2 = nn.Sequential(nn.LayerNorm(D), _mlp(D, 2 * D, out_dim))
        if self.n_lags:  # the query-progress gains start at zero: no copying until learned
            width = 1 + self.n_mean + self.n_sigma + self.n_lags
            gains = torch.tensor(
                [k * width + 1 + self.n_mean + self.n_sigma + j for k in range(K) for j in range(self.n_lags)]
            )
            with torch.no_grad():
                for dec in (self.decoder1, self.decoder2):
                    last = dec[1][2]  # type: ignore[index]
                    assert isinstance(last, nn.Linear)
                    last.weight[gains] = 0.0
                    last.bias[gains] = 0.0
        # GNN refinement
        self.summary_steps = 10
        self.register_buffer(
            "summary_index", torch.linspace(F / self.summary_steps - 1, F - 1, self.summary_steps).round().long()
        )
        self.traj_summary = _mlp(self.summary_steps * 2 + K, D, D)
        self.edge_bias = _mlp(5, 32, config.heads)
        self.edge_value = nn.Linear(5 * config.heads, D)
        self.gnn_norm = nn.LayerNorm(D)
        self.gnn_attn = MaskedAttention(D, config.heads)
        self.gnn_ff = nn.Sequential(nn.LayerNorm(D), _mlp(D, 2 * D, D))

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
        query_xy: Tensor,
        query_agent: Tensor,
        predict_index: Tensor,
        predict_valid: Tensor,
    ) -> tuple[GMMTensors, GMMTensors | None]:
        """`encode` then `query_head` (arguments as there); returns (refined, first decoding)."""
        emb = self.encode(
            agent_history, agent_history_valid, agent_valid, agent_xy, agent_heading, lane_points, lane_valid
        )
        return self.query_head(
            emb, agent_xy, agent_heading, agent_speed, query_xy, query_agent, predict_index, predict_valid
        )

    # ------------------------------------------------------------------ encoder
    def encode(
        self,
        agent_history: Tensor,
        agent_history_valid: Tensor,
        agent_valid: Tensor,
        agent_xy: Tensor,
        agent_heading: Tensor,
        lane_points: Tensor,
        lane_valid: Tensor,
    ) -> Tensor:
        """Scene encoder.

        Args:
            agent_history: (B, A, H, AGENT_FEATURES).
            agent_history_valid: (B, A, H) float mask.
            agent_valid: (B, A) float mask (padding 0).
            agent_xy: (B, A, 2) current positions [m].
            agent_heading: (B, A) current headings [rad].
            lane_points: (B, L, P, LANE_FEATURES); L may be 0.
            lane_valid: (B, L, P) float mask.

        Returns:
            (B, A, D) agent embeddings (zero for padded agents).
        """
        B, A, H = agent_history.shape[0], agent_history.shape[1], agent_history.shape[2]
        cos, sin = _rotation(agent_heading)
        hist_xy = agent_history[..., 0:2] * self.pos_scale
        local_xy = _to_local(hist_xy, agent_xy[:, :, None, :], cos[..., None], sin[..., None]) / 10.0
        vel = agent_history[..., 2:4]
        local_v = torch.stack(
            [
                vel[..., 0] * cos[..., None] + vel[..., 1] * sin[..., None],
                -vel[..., 0] * sin[..., None] + vel[..., 1] * cos[..., None],
            ],
            dim=-1,
        )
        step_in = torch.cat([agent_history, local_xy, local_v], dim=-1) * agent_history_valid[..., None]
        x = self.history_in(step_in).reshape(B * A, H, -1)
        _, (h_n, _) = self.lstm(x)
        speed = torch.linalg.vector_norm(agent_history[:, :, -1, 2:4], dim=-1)
        agent = self.agent_in(
            torch.cat(
                [
                    h_n[-1].reshape(B, A, -1),
                    agent_xy / self.pos_scale,
                    cos[..., None],
                    sin[..., None],
                    speed[..., None],
                ],
                dim=-1,
            )
        )
        lanes = self.lane_encoder(lane_points, lane_valid)
        lane_centre = (lane_points[..., 0:2] * lane_valid[..., None]).sum(2) / lane_valid.sum(2).clamp(min=1.0)[
            ..., None
        ]
        lanes = lanes + self.lane_pos(lane_centre)
        lane_mask = lane_valid.amax(dim=2)
        for to_lane, to_agent in zip(self.agent_lane, self.agent_agent, strict=True):
            agent = to_lane(agent, lanes, lane_mask)
            agent = to_agent(agent, agent, agent_valid)
        return self.encoder_norm(agent) * agent_valid[..., None]

    # --------------------------------------------------------------- query head
    def query_head(
        self,
        agent_emb: Tensor,
        agent_xy: Tensor,
        agent_heading: Tensor,
        agent_speed: Tensor,
        query_xy: Tensor,
        query_agent: Tensor,
        predict_index: Tensor,
        predict_valid: Tensor,
        with_first: bool = True,
        decode_steps: Tensor | None = None,
    ) -> tuple[GMMTensors, GMMTensors | None]:
        """Decode GMMs of the predicted agents for each query.

        Args:
            agent_emb: (B, A, D) from `encode`.
            agent_xy: (B, A, 2) current positions [m].
            agent_heading: (B, A) current headings [rad].
            agent_speed: (B, A) current speeds [m/s].
            query_xy: (B, Q, F, 2) query trajectories [m] (ignored where ``query_agent`` < 0).
            query_agent: (B, Q) int64 index of the query agent, -1 for a marginal query.
            predict_index: (B, N) int64 agent indices to predict.
            predict_valid: (B, N) float mask over ``predict_index``.
            with_first: also return the first decoding's full GMM (training's auxiliary loss);
                inference passes False and skips it.
            decode_steps: (F',) int64 future-step indices at which the refined GMM is decoded
                (default all F): the same values as the full decoding at those steps, fewer to compute
                (the fused select graph's strided KL, `export.select_graph`).

        Returns:
            The refined GMM and the first decoding's GMM (or None), each (B, Q, N, ...), the refined
            one with F' steps when ``decode_steps`` is given.
        """
        B, Q, N = query_xy.shape[0], query_xy.shape[1], predict_index.shape[1]
        D = agent_emb.shape[-1]
        idx = predict_index.clamp(min=0)
        tgt_emb = torch.gather(agent_emb, 1, idx[..., None].expand(B, N, D))
        tgt_xy = torch.gather(agent_xy, 1, idx[..., None].expand(B, N, 2))
        tgt_heading = torch.gather(agent_heading, 1, idx)
        tgt_speed = torch.gather(agent_speed, 1, idx)
        cos, sin = _rotation(tgt_heading)  # (B, N)

        fusion = self.config.fusion
        q_feat = None
        progress: Tensor | None = None
        if fusion != Fusion.NONE:
            stride = self.config.query_stride
            q_pts = query_xy[:, :, stride - 1 :: stride, :]  # (B, Q, F', 2)
            rel = _to_local(
                q_pts[:, :, None], tgt_xy[:, None, :, None, :], cos[:, None, :, None], sin[:, None, :, None]
            )
            q_idx = query_agent.clamp(min=0)
            q_emb = torch.gather(agent_emb, 1, q_idx[..., None].expand(B, Q, D))
            q_xy = torch.gather(agent_xy, 1, q_idx[..., None].expand(B, Q, 2))
            q_now = _to_local(q_xy[:, :, None, :], tgt_xy[:, None], cos[:, None], sin[:, None])  # (B, Q, N, 2)
            is_self = (q_idx[:, :, None] == predict_index[:, None, :]).to(agent_emb.dtype)
            dist = torch.linalg.vector_norm(q_now, dim=-1, keepdim=True)
            parts = [rel.reshape(B, Q, N, -1) / self.pos_scale]
            if self.config.query_relative:
                t_q = self.time_s[stride - 1 :: stride]  # (F',)
                # time-aligned gap: query minus the target's constant-velocity position, target frame
                tgt_cv = tgt_speed[:, None, :, None] * t_q  # (B, 1, N, F')
                gap = rel - torch.stack([tgt_cv.expand_as(rel[..., 0]), torch.zeros_like(rel[..., 0])], dim=-1)
                # the query's deviation from its own constant velocity, rotated into the target frame
                q_heading = torch.gather(agent_heading, 1, q_idx)
                q_speed = torch.gather(agent_speed, 1, q_idx)
                q_cv = (
                    q_xy[:, :, None, :]
                    + (q_speed[..., None] * t_q)[..., None]
                    * torch.stack([torch.cos(q_heading), torch.sin(q_heading)], dim=-1)[:, :, None, :]
                )  # (B, Q, F', 2)
                dev = q_pts - q_cv
                dev_x = dev[:, :, None, :, 0] * cos[:, None, :, None] + dev[:, :, None, :, 1] * sin[:, None, :, None]
                dev_y = -dev[:, :, None, :, 0] * sin[:, None, :, None] + dev[:, :, None, :, 1] * cos[:, None, :, None]
                parts += [
                    gap.reshape(B, Q, N, -1) / self.pos_scale,
                    torch.stack([dev_x, dev_y], -1).reshape(B, Q, N, -1) / 10.0,
                ]
            geom = torch.cat([*parts, q_now / self.pos_scale, dist / self.pos_scale, is_self[..., None]], dim=-1)
            # the encoder's first layer on [geometry, query embedding], with the embedding's part
            # applied once per query instead of once per (query, target) pair (same math)
            enc_in: nn.Linear = self.query_encoder[0]  # type: ignore[assignment]
            g = geom.shape[-1]
            pre = nn.functional.linear(geom, enc_in.weight[:, :g], enc_in.bias)
            pre = pre + nn.functional.linear(q_emb, enc_in.weight[:, g:])[:, :, None, :]
            conditional = (query_agent >= 0).to(agent_emb.dtype)[:, :, None, None]
            q_feat = self.query_encoder[2](torch.relu(pre)) * conditional
            if self.n_lags:
                progress = self._query_progress(query_xy, q_xy, torch.gather(agent_speed, 1, q_idx))
                progress = progress * conditional  # (B, Q, F, lags)

        if q_feat is not None and fusion in (Fusion.EARLY, Fusion.EARLY_LATE):
            h = tgt_emb[:, None].expand(B, Q, N, D)
            h = h + self.fuse(h + q_feat)
        else:  # the first decoding's input does not depend on the query: decode it once
            h = tgt_emb[:, None]  # (B, 1, N, D), broadcast over Q where the query enters
        raw1 = self._raw(self.decoder1, h)
        if progress is not None:  # the progress term makes the first decoding's means query-dependent
            raw1 = raw1.expand(B, Q, *raw1.shape[2:])
        first = None
        if with_first:
            g1 = self._gmm_from_raw(raw1, tgt_xy, cos, sin, tgt_speed, progress)
            first = GMMTensors(*(t.expand(B, Q, *t.shape[2:]) for t in (g1.logits, g1.means, g1.log_sigmas, g1.rho)))

        # GNN refinement among the predicted agents: each node sees a summary of its first decoding
        probs = torch.softmax(raw1[..., 0], dim=-1)  # (B, Q, N, K)
        local_means = self._local_means(raw1, tgt_speed, self.summary_index, progress)  # (B, Q, N, K, S, 2)
        mean_traj = (probs[..., None, None] * local_means).sum(dim=3)  # (B, Q, N, S, 2)
        summary = torch.cat([mean_traj.reshape(B, mean_traj.shape[1], N, -1) / self.pos_scale, probs], dim=-1)
        node = h + self.traj_summary(summary)
        if q_feat is not None and fusion in (Fusion.LATE, Fusion.EARLY_LATE):
            node = node + q_feat
        node = node.expand(B, Q, N, D)
        rel_j = _to_local(tgt_xy[:, None, :, :], tgt_xy[:, :, None, :], cos[:, :, None], sin[:, :, None])  # (B,N,N,2)
        d_heading = tgt_heading[:, None, :] - tgt_heading[:, :, None]
        edges = torch.cat(
            [
                rel_j / self.pos_scale,
                torch.linalg.vector_norm(rel_j, dim=-1, keepdim=True) / self.pos_scale,
                torch.cos(d_heading)[..., None],
                torch.sin(d_heading)[..., None],
            ],
            dim=-1,
        )  # (B, N, N, 5)
        heads = self.config.heads
        bias = self.edge_bias(edges).permute(0, 3, 1, 2)  # (B, heads, N, N)
        bias = bias[:, None].expand(B, Q, heads, N, N).reshape(B * Q, heads, N, N)
        flat = self.gnn_norm(node.reshape(B * Q, N, D))
        key_mask = predict_valid[:, None].expand(B, Q, N).reshape(B * Q, N)
        msg, weights = self.gnn_attn(flat, flat, key_mask, bias)
        # edge features averaged with the attention weights; edges do not depend on the query
        # (one batched matmul over the target m: onnxruntime's Einsum is several times slower here)
        w_m = weights.reshape(B, Q * heads, N, N).transpose(1, 2)  # (B, N_m, Q*heads, N_n)
        agg_edges = torch.matmul(w_m, edges).reshape(B, N, Q, heads * 5).transpose(1, 2)  # (B, Q, N, heads*5)
        msg = msg + self.edge_value(agg_edges.reshape(B * Q, N, heads * 5))
        node = node + msg.reshape(B, Q, N, D)
        node = node + self.gnn_ff(node)
        raw2 = self._raw(self.decoder2, node)
        refined = self._gmm_from_raw(raw2, tgt_xy, cos, sin, tgt_speed, progress, decode_steps)
        return refined, first

    def _raw(self, decoder: nn.Module, h: Tensor) -> Tensor:
        """h (B, Q, N, D) → raw decoder outputs (B, Q, N, K, 1 + mean + sigma coefficients)."""
        B, Q, N = h.shape[0], h.shape[1], h.shape[2]
        return decoder(h).reshape(B, Q, N, self.config.num_modes, 1 + self.n_mean + self.n_sigma + self.n_lags)

    def _query_progress(self, query_xy: Tensor, q_xy: Tensor, q_speed: Tensor) -> Tensor:
        """The query's along-path progress minus constant speed, lagged: (B, Q, F, lags) [m].

        ``p(t) = s(t) - v t`` with ``s`` the arc length of the query path from its current
        position; lag ``l`` (``l * QUERY_LAG_STEPS`` steps) shifts it later in time, zero before.
        """
        pts = torch.cat([q_xy[:, :, None, :], query_xy], dim=2)  # (B, Q, 1 + F, 2)
        arc = torch.cumsum(torch.linalg.vector_norm(pts[:, :, 1:] - pts[:, :, :-1], dim=-1), dim=-1)
        p = arc - q_speed[..., None] * self.time_s  # (B, Q, F)
        F = p.shape[-1]
        lagged = [p]
        for lag in range(1, self.n_lags):
            k = min(F, lag * QUERY_LAG_STEPS)
            lagged.append(torch.cat([torch.zeros_like(p[..., :k]), p[..., : F - k]], dim=-1))
        return torch.stack(lagged, dim=-1)

    def _local_means(self, raw: Tensor, speed: Tensor, steps: Tensor, progress: Tensor | None = None) -> Tensor:
        """Mode means in each target's own frame at the given step indices: (B, Q, N, K, S, 2)."""
        B, Q, N, K = raw.shape[0], raw.shape[1], raw.shape[2], raw.shape[3]
        coeff = raw[..., 1 : 1 + self.n_mean].reshape(B, Q, N, K, self.config.poly_degree, 2)
        basis_t = self.mean_basis[steps].T * 10.0  # (degree, S)
        cv = speed[:, None, :, None, None] * self.time_s[steps]
        lx = _rows_matmul(coeff[..., 0], basis_t) + cv
        if progress is not None and self.n_lags:
            s_end = 1 + self.n_mean + self.n_sigma
            lx = lx + _progress_term(raw[..., s_end:], progress[:, :, steps])
        return torch.stack([lx, _rows_matmul(coeff[..., 1], basis_t)], dim=-1)

    def _gmm_from_raw(
        self,
        raw: Tensor,
        tgt_xy: Tensor,
        cos: Tensor,
        sin: Tensor,
        speed: Tensor,
        progress: Tensor | None = None,
        steps: Tensor | None = None,
    ) -> GMMTensors:
        """Raw decoder outputs → GMM in the ego frame; geometry tensors are (B, N[, 2]).

        With ``progress`` (B, Q, F, lags) from `_query_progress`, each mode's along-track offset
        also gets ``sum_l g_kl p_l(t)``, gains ``g`` decoded per target and mode (a follower that
        copies its leader's slowing down, with a lag, is one linear term away). ``steps`` (F',)
        decodes only those future steps (default all F).
        """
        B, Q, N, K = raw.shape[0], raw.shape[1], raw.shape[2], raw.shape[3]
        logits = raw[..., 0]
        coeff = raw[..., 1 : 1 + self.n_mean].reshape(B, Q, N, K, self.config.poly_degree, 2)
        s_end = 1 + self.n_mean + self.n_sigma
        s_coeff = raw[..., 1 + self.n_mean : s_end].reshape(B, Q, N, K, self.config.sigma_degree + 1, 3)
        mean_basis, sigma_basis, time_s = self.mean_basis, self.sigma_basis, self.time_s
        if steps is not None:
            mean_basis, sigma_basis, time_s = mean_basis[steps], sigma_basis[steps], time_s[steps]
            progress = None if progress is None else progress[:, :, steps]
        basis_t = mean_basis.T * 10.0  # (degree, F)
        cv = speed[:, None, :, None, None] * time_s  # (B, 1, N, 1, F)
        lx = _rows_matmul(coeff[..., 0], basis_t) + cv
        if progress is not None and self.n_lags:
            lx = lx + _progress_term(raw[..., s_end:], progress)
        ly = _rows_matmul(coeff[..., 1], basis_t)
        c = cos[:, None, :, None, None]
        s = sin[:, None, :, None, None]
        x = tgt_xy[:, None, :, None, None, 0] + c * lx - s * ly
        y = tgt_xy[:, None, :, None, None, 1] + s * lx + c * ly
        means = torch.stack([x, y], dim=-1)
        sig = [_rows_matmul(s_coeff[..., i], sigma_basis.T) for i in range(3)]  # 3 x (B, Q, N, K, F)
        lo, hi = self.config.log_sigma_min, self.config.log_sigma_max
        log_a = lo + (hi - lo) * torch.sigmoid(sig[0] + 0.5)
        log_b = lo + (hi - lo) * torch.sigmoid(sig[1])
        rho_l = 0.9 * torch.tanh(sig[2])
        a2, b2 = torch.exp(2 * log_a), torch.exp(2 * log_b)
        ab = torch.exp(log_a + log_b) * rho_l
        sxx = c * c * a2 - 2 * c * s * ab + s * s * b2
        syy = s * s * a2 + 2 * c * s * ab + c * c * b2
        sxy = c * s * (a2 - b2) + (c * c - s * s) * ab
        log_sx = 0.5 * torch.log(sxx)
        log_sy = 0.5 * torch.log(syy)
        rho = (sxy * torch.exp(-log_sx - log_sy)).clamp(-0.95, 0.95)
        return GMMTensors(logits=logits, means=means, log_sigmas=torch.stack([log_sx, log_sy], dim=-1), rho=rho)
