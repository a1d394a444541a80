"""The fast scorer: the default ranking distilled onto the encoder's agent embeddings (numpy only).

The default ranking (`cbp_prio.selection` strategy ``combined``) needs conditional decoding: the fused
MI graph (7 x C query rows) and the maneuver call ((1 + P) x C rows). ``strategy="fast"`` needs none:
one encoder run, then a small network on each (ego, candidate) pair, then the final marginal of the
selected agents. The network reads the ego's and the candidate's embeddings (the encoder's output, which
already summarises the scene around each agent) and the pair geometry of the combiner
(`cbp_prio.combiner.GEOMETRY_INPUTS`), and predicts the ``combined`` logit, distilled by regression on
scenes of training networks (``cbp-prio fit-fast``, `fit_fast_scorer`; no labels needed: the teacher is
the models folder's own ``combined``). It ships next to the graphs as ``fast_scorer.json``, listed in the
manifest as ``graphs.fast_scorer`` with its sha256.

Shapes: R rows (pairs), D embedding width, G geometry inputs, H1 / H2 hidden units.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat
from cbp_prio.combiner import INPUTS, design_matrix
from cbp_prio.errors import ModelFileError

FAST_FILE: Final = "fast_scorer.json"
FAST_KEY: Final = "fast_scorer"
"""Key of the fast scorer in the manifest (``{"file", "sha256"}``)."""
FORMAT_VERSION: Final = 1
GEOMETRY_INPUTS: Final = INPUTS[INPUTS.index("log_distance"):]
"""The combiner inputs that need no model call (geometry, leader / follower), in `cbp_prio.combiner.INPUTS` order."""


def fast_inputs(agent_emb: NDArrayFloat, geometry: Mapping[str, NDArrayFloat]) -> NDArrayFloat:
    """The fast scorer's inputs of every candidate of one scene.

    Args:
        agent_emb: (A, D) agent embeddings (ego first).
        geometry: `cbp_prio.pair_scores.pair_geometry` of candidates 1..A-1.

    Returns:
        (C, 2 D + G) float64: ego embedding, candidate embedding, geometry inputs.
    """
    emb = np.asarray(agent_emb, dtype=np.float64)
    c = emb.shape[0] - 1
    zeros = np.zeros(c)
    scores = {"reacts": zeros, "affects": zeros, "affects_shift_m": zeros, **geometry}
    geo = design_matrix(scores)[:, INPUTS.index("log_distance"):]
    return np.concatenate([np.repeat(emb[:1], c, axis=0), emb[1:], geo], axis=1)


@dataclass(frozen=True, eq=False)
class FastScorer:
    """A fitted two-hidden-layer tanh network predicting the ``combined`` logit.

    Attributes:
        mean: (I,) input means.
        scale: (I,) input standard deviations.
        w1: (I, H1), b1: (H1,), w2: (H1, H2), b2: (H2,), w3: (H2,), b3: the layers.
        fitted_on: what it was fitted on, for the record.
    """

    mean: NDArrayFloat
    scale: NDArrayFloat
    w1: NDArrayFloat
    b1: NDArrayFloat
    w2: NDArrayFloat
    b2: NDArrayFloat
    w3: NDArrayFloat
    b3: float
    fitted_on: Mapping[str, Any] | None = None

    def score_of(self, x: NDArrayFloat) -> NDArrayFloat:
        """Predicted ``combined`` logits.

        Args:
            x: (R, I) `fast_inputs` rows.

        Returns:
            (R,) scores, higher = more important.
        """
        z = (np.asarray(x, dtype=np.float64) - self.mean) / self.scale
        h = np.tanh(np.tanh(z @ self.w1 + self.b1) @ self.w2 + self.b2)
        return np.asarray(h @ self.w3 + self.b3)

    def to_json(self) -> dict[str, Any]:
        """JSON form (`from_json` reads it back)."""
        arrays = {k: getattr(self, k).tolist() for k in ("mean", "scale", "w1", "b1", "w2", "b2", "w3")}
        return {"format_version": FORMAT_VERSION, "geometry_inputs": list(GEOMETRY_INPUTS), **arrays,
                "b3": float(self.b3), "fitted_on": dict(self.fitted_on or {})}

    @classmethod
    def from_json(cls, data: Mapping[str, Any], where: str = FAST_FILE) -> FastScorer:
        """Parse and check the JSON form.

        Args:
            data: from `to_json`.
            where: for messages.

        Returns:
            The scorer.

        Raises:
            ModelFileError: another format, or arrays of inconsistent shapes or not finite.
        """
        if data.get("format_version") != FORMAT_VERSION or tuple(data.get("geometry_inputs", ())) != GEOMETRY_INPUTS:
            raise ModelFileError(f"{where}: fast scorer format {data.get('format_version')!r}; this runtime reads "
                                 f"format {FORMAT_VERSION} with geometry inputs {GEOMETRY_INPUTS}")
        try:
            a = {k: np.asarray(data[k], dtype=np.float64) for k in ("mean", "scale", "w1", "b1", "w2", "b2", "w3")}
            b3 = float(data["b3"])
        except (KeyError, TypeError, ValueError) as e:
            raise ModelFileError(f"{where}: malformed fast scorer ({e})") from e
        n_in = a["mean"].shape[0] if a["mean"].ndim == 1 else -1
        ok = (a["scale"].shape == (n_in,) and a["w1"].ndim == 2 and a["w1"].shape[0] == n_in
              and a["b1"].shape == a["w1"].shape[1:] and a["w2"].ndim == 2 and a["w2"].shape[0] == a["w1"].shape[1]
              and a["b2"].shape == a["w2"].shape[1:] and a["w3"].shape == a["w2"].shape[1:]
              and bool(np.all(a["scale"] > 0)) and all(np.isfinite(v).all() for v in a.values()))
        if not ok:
            raise ModelFileError(f"{where}: fast scorer arrays have inconsistent shapes or non-finite values")
        return cls(**a, b3=b3, fitted_on=dict(data.get("fitted_on", {})))


def fit_fast_scorer(
    x: NDArrayFloat, y: NDArrayFloat, hidden: tuple[int, int] = (64, 32), l2: float = 1e-4, steps: int = 2000,
    seed: int = 0,
) -> FastScorer:
    """Fit by full-batch Adam on the squared error to the teacher's scores (deterministic for a seed).

    Args:
        x: (R, I) `fast_inputs` rows.
        y: (R,) the teacher's scores.
        hidden: (H1, H2).
        l2: weight decay on the weights.
        steps: optimiser steps.
        seed: initialisation seed.

    Returns:
        The scorer.

    Raises:
        ValueError: shapes disagree or fewer than 2 rows.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    if x.ndim != 2 or x.shape[0] != y.shape[0] or x.shape[0] < 2:
        raise ValueError(f"fit_fast_scorer: x {x.shape} and y {y.shape} do not match (or fewer than 2 rows)")
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    scale = np.where(std > 1e-9, std, 1.0)
    z = (x - mean) / scale
    y_mean, y_std = float(y.mean()), float(y.std()) or 1.0
    t = (y - y_mean) / y_std
    rng = np.random.default_rng(seed)
    n_in, (h1, h2), n = z.shape[1], hidden, z.shape[0]
    p = {"w1": rng.normal(0, 1 / np.sqrt(n_in), (n_in, h1)), "b1": np.zeros(h1),
         "w2": rng.normal(0, 1 / np.sqrt(h1), (h1, h2)), "b2": np.zeros(h2),
         "w3": rng.normal(0, 1 / np.sqrt(h2), h2), "b3": np.zeros(1)}
    m = {k: np.zeros_like(v) for k, v in p.items()}
    v = {k: np.zeros_like(a) for k, a in p.items()}
    lr, beta1, beta2 = 0.01, 0.9, 0.999
    for step in range(1, steps + 1):
        a1 = np.tanh(z @ p["w1"] + p["b1"])
        a2 = np.tanh(a1 @ p["w2"] + p["b2"])
        out = a2 @ p["w3"] + p["b3"][0]
        g = 2.0 * (out - t) / n
        g2 = np.outer(g, p["w3"]) * (1 - a2 * a2)
        g1 = (g2 @ p["w2"].T) * (1 - a1 * a1)
        grads = {"w3": a2.T @ g + l2 * p["w3"], "b3": np.array([g.sum()]), "w2": a1.T @ g2 + l2 * p["w2"],
                 "b2": g2.sum(axis=0), "w1": z.T @ g1 + l2 * p["w1"], "b1": g1.sum(axis=0)}
        for k, gk in grads.items():
            m[k] = beta1 * m[k] + (1 - beta1) * gk
            v[k] = beta2 * v[k] + (1 - beta2) * gk * gk
            p[k] = p[k] - lr * (m[k] / (1 - beta1**step)) / (np.sqrt(v[k] / (1 - beta2**step)) + 1e-8)
    # fold the target's standardisation into the last layer
    return FastScorer(mean, scale, p["w1"], p["b1"], p["w2"], p["b2"], p["w3"] * y_std,
                      float(p["b3"][0] * y_std + y_mean))
