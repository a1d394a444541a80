"""The learned combiner: one ranking from both directions of influence and the pair geometry (numpy only).

`cbp_prio.pair_scores` measures, per candidate, how much the ego's options move it ("reacts") and how
much it moves the ego ("affects"), plus the geometry of the pair; a fixed rule combines them badly
(the max of per-scene ranks does no better than either alone, docs/interactivity.md). The combiner is
a small network fitted on the causal labels of *training-network* counterfactual branches only
(``cbp-prio fit-combiner``, `cbp_prio.causal.fit_combiner`), never on the held-out benchmark, and
shipped next to the model's graphs as ``combiner.json`` (listed in the manifest with its sha256).

Inputs (`design_matrix`, `INPUTS`): log(1 + x) of the KL scores (the ego's maneuvers on the agent, the
agent's own maneuvers on the ego) and the removal shift, the
geometry scaled to O(1), the leader / follower indicators of the ego's corridor. Not the MI: its 7 x C
rows of conditional decoding add nothing to the cross-validated AUROC (``fit-combiner``'s ``with_mi``
control). Model: per label a
head (`Head`: standardised inputs -> one tanh hidden layer -> logit; ``hidden = 0``: logistic
regression), and the ranking score P(the agent reacts to or affects the ego) (`Combiner`). Higher =
more important; `cbp_prio.select`'s default strategy ranks by it.

Shapes: R rows (candidates), D inputs, H hidden units.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat
from cbp_prio.errors import ModelFileError

COMBINER_FILE: Final = "combiner.json"
COMBINER_KEY: Final = "combiner"
"""Key of the combiner in the manifest (``{"file", "sha256"}``)."""
FORMAT_VERSION: Final = 1
INPUTS: Final = (
    "log_reacts", "log_kl_keep", "log_kl_brake", "log_kl_accelerate", "log_kl_lane_change",
    "log_kl_stop", "log_affects", "log_affects_shift", "log_affects_plan", "log_kl_agent_keep", "log_kl_agent_brake",
    "log_kl_agent_accelerate", "log_distance", "longitudinal", "lateral", "abs_lateral", "heading_cos",
    "heading_sin", "speed", "ego_speed", "closing_speed", "log_cv_min_distance", "cv_time_to_min",
    "leader", "second_ahead", "follower", "second_behind",
)
"""The combiner's inputs, in `design_matrix` order."""


def design_matrix(scores: Mapping[str, NDArrayFloat]) -> NDArrayFloat:
    """The combiner's inputs (`INPUTS`) from the per-candidate scores.

    Args:
        scores: name -> (R,) arrays: ``reacts``, ``kl_<maneuver>`` (missing maneuvers: absent or 0),
            ``affects``, ``affects_shift_m``, the `cbp_prio.pair_scores.GEOMETRY_FEATURES`, ``affects_plan`` and
            ``kl_agent_<maneuver>`` (`cbp_prio.maneuvers.AGENT_MANEUVERS`; absent: 0).

    Returns:
        (R, D) float64.
    """
    def col(name: str) -> NDArrayFloat:
        return np.asarray(scores[name], dtype=np.float64)

    n = col("distance_m").shape[0]

    def opt(name: str) -> NDArrayFloat:
        return np.asarray(scores[name], dtype=np.float64) if name in scores else np.zeros(n)

    def log1p(x: NDArrayFloat) -> NDArrayFloat:
        return np.log1p(np.maximum(x, 0.0))

    lane_change = np.maximum(opt("kl_lane_change_left"), opt("kl_lane_change_right"))
    cols = [
        log1p(col("reacts")), log1p(opt("kl_keep")), log1p(opt("kl_brake")),
        log1p(opt("kl_accelerate")), log1p(lane_change), log1p(opt("kl_stop_before_junction")),
        log1p(col("affects")), log1p(col("affects_shift_m")), log1p(opt("affects_plan")), log1p(opt("kl_agent_keep")),
        log1p(opt("kl_agent_brake")), log1p(opt("kl_agent_accelerate")), log1p(col("distance_m")),
        col("longitudinal_m") / 50.0, col("lateral_m") / 10.0, np.abs(col("lateral_m")) / 10.0,
        col("heading_cos"), col("heading_sin"), col("speed_mps") / 15.0, col("ego_speed_mps") / 15.0,
        col("closing_speed_mps") / 15.0, log1p(col("cv_min_distance_m")), col("cv_time_to_min_s") / 8.0,
        col("corridor_rank_ahead") == 1, col("corridor_rank_ahead") == 2,
        col("corridor_rank_behind") == 1, col("corridor_rank_behind") == 2,
    ]
    return np.stack(cols, axis=-1).astype(np.float64)


@dataclass(frozen=True, eq=False)
class Head:
    """One fitted network: standardised inputs -> tanh hidden layer -> logit of one label.

    Attributes:
        mean: (D,) input means (standardisation).
        scale: (D,) input standard deviations.
        w1: (D, H) hidden weights (H = 0: logistic regression).
        b1: (H,) hidden biases.
        w2: (H,) output weights on the hidden units, or (D,) on the inputs when H = 0.
        b2: output bias.
    """

    mean: NDArrayFloat
    scale: NDArrayFloat
    w1: NDArrayFloat
    b1: NDArrayFloat
    w2: NDArrayFloat
    b2: float

    def logit_of(self, x: NDArrayFloat) -> NDArrayFloat:
        """Logits of a design matrix (`design_matrix`).

        Args:
            x: (R, D).

        Returns:
            (R,) logits.
        """
        z = (np.asarray(x, dtype=np.float64) - self.mean) / self.scale
        if self.w1.shape[1] == 0:
            return np.asarray(z @ self.w2 + self.b2)
        return np.asarray(np.tanh(z @ self.w1 + self.b1) @ self.w2 + self.b2)

    def to_json(self) -> dict[str, Any]:
        """JSON form."""
        return {"mean": self.mean.tolist(), "scale": self.scale.tolist(), "w1": self.w1.tolist(),
                "b1": self.b1.tolist(), "w2": self.w2.tolist(), "b2": float(self.b2)}

    @classmethod
    def from_json(cls, data: Mapping[str, Any], where: str) -> Head:
        """Parse and check one head.

        Args:
            data: from `to_json`.
            where: for messages.

        Returns:
            The head.

        Raises:
            ModelFileError: arrays of the wrong shapes or not finite.
        """
        d = len(INPUTS)
        try:
            mean, scale = np.asarray(data["mean"], float), np.asarray(data["scale"], float)
            w1 = np.asarray(data["w1"], float).reshape(d, -1)
            b1, w2 = np.asarray(data["b1"], float), np.asarray(data["w2"], float)
            b2 = float(data["b2"])
        except (KeyError, TypeError, ValueError) as e:
            raise ModelFileError(f"{where}: malformed combiner head ({e})") from e
        h = w1.shape[1]
        if (mean.shape != (d,) or scale.shape != (d,) or b1.shape != (h,) or w2.shape != ((h,) if h else (d,))
                or not np.all(scale > 0) or not all(np.isfinite(a).all() for a in (mean, w1, b1, w2, [b2]))):
            raise ModelFileError(f"{where}: combiner head arrays have wrong shapes or non-finite values")
        return cls(mean, scale, w1, b1, w2, b2)


@dataclass(frozen=True, eq=False)
class Combiner:
    """A fitted combiner: a head per label (module docstring).

    The ranking score is the logit of P(either): the ``either`` head's when there is one, else
    ``1 - (1 - P(reacts)) (1 - P(affects))`` from the two direction heads (the agents that react to
    the ego and those that affect it are mostly different agents, the followers and the leaders, so a
    single linear score cannot rank both high; two heads and their union can).

    Attributes:
        heads: label -> head (``reacts_to_ego`` and ``affects_ego``, or ``either``).
        fitted_on: what it was fitted on (folder, rows, scenes, knobs), for the record.
    """

    heads: Mapping[str, Head]
    fitted_on: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        if "either" not in self.heads and not {"reacts_to_ego", "affects_ego"} <= set(self.heads):
            raise ValueError(f"Combiner: needs an 'either' head or both direction heads, got {sorted(self.heads)}")

    def probabilities(self, scores: Mapping[str, NDArrayFloat]) -> dict[str, NDArrayFloat]:
        """P(label) of each candidate per head, and ``either``.

        Args:
            scores: see `design_matrix`.

        Returns:
            Label -> (R,) probabilities.
        """
        return self.probabilities_of(design_matrix(scores))

    def probabilities_of(self, x: NDArrayFloat) -> dict[str, NDArrayFloat]:
        """`probabilities` of a design matrix.

        Args:
            x: (R, D).

        Returns:
            Label -> (R,) probabilities.
        """
        out = {k: _sigmoid(h.logit_of(x)) for k, h in self.heads.items()}
        if "either" not in out:
            out["either"] = 1.0 - (1.0 - out["reacts_to_ego"]) * (1.0 - out["affects_ego"])
        return out

    def logit(self, scores: Mapping[str, NDArrayFloat]) -> NDArrayFloat:
        """The ranking score of each candidate (higher = more important).

        Args:
            scores: see `design_matrix`.

        Returns:
            (R,) logits of P(either).
        """
        return self.logit_of(design_matrix(scores))

    def logit_of(self, x: NDArrayFloat) -> NDArrayFloat:
        """`logit` of a design matrix.

        Args:
            x: (R, D).

        Returns:
            (R,) logits of P(either).
        """
        if "either" in self.heads:
            return self.heads["either"].logit_of(x)
        p_not_r = _sigmoid(-self.heads["reacts_to_ego"].logit_of(x))
        p_not_a = _sigmoid(-self.heads["affects_ego"].logit_of(x))
        p = np.clip(1.0 - p_not_r * p_not_a, 1e-12, 1.0 - 1e-12)
        return np.asarray(np.log(p) - np.log1p(-p))

    def to_json(self) -> dict[str, Any]:
        """JSON form (`from_json` reads it back).

        Returns:
            The dict.
        """
        return {"format_version": FORMAT_VERSION, "inputs": list(INPUTS),
                "heads": {k: h.to_json() for k, h in self.heads.items()}, "fitted_on": dict(self.fitted_on or {})}

    @classmethod
    def from_json(cls, data: Mapping[str, Any], where: str = COMBINER_FILE) -> Combiner:
        """Parse and check the JSON form.

        Args:
            data: from `to_json`.
            where: the file, for messages.

        Returns:
            The combiner.

        Raises:
            ModelFileError: another format version, other inputs, or malformed heads.
        """
        if data.get("format_version") != FORMAT_VERSION or tuple(data.get("inputs", ())) != INPUTS:
            raise ModelFileError(f"{where}: combiner format {data.get('format_version')!r} with inputs "
                                 f"{data.get('inputs')!r}; this runtime reads format {FORMAT_VERSION} with {INPUTS} "
                                 "(fit it again: cbp-prio fit-combiner)")
        heads = data.get("heads")
        if not isinstance(heads, dict) or not heads:
            raise ModelFileError(f"{where}: combiner without heads")
        try:
            return cls({str(k): Head.from_json(v, f"{where} heads.{k}") for k, v in heads.items()},
                       dict(data.get("fitted_on", {})))
        except ValueError as e:
            raise ModelFileError(f"{where}: {e}") from e


def _sigmoid(x: NDArrayFloat) -> NDArrayFloat:
    return np.asarray(0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, dtype=np.float64))))


def fit_combiner(
    x: NDArrayFloat,
    y: NDArrayFloat | NDArrayBool,
    hidden: int = 16,
    l2: float = 1e-3,
    steps: int = 3000,
    seed: int = 0,
) -> Head:
    """Fit one head by full-batch Adam on the logistic loss (deterministic for a seed).

    Args:
        x: (R, D) `design_matrix` rows (a shipped combiner has D = len(`INPUTS`); other widths serve
            controls that add or drop an input).
        y: (R,) 0/1 labels.
        hidden: H hidden units (0: logistic regression).
        l2: weight decay on the weights (not the biases), per row.
        steps: optimiser steps.
        seed: initialisation seed.

    Returns:
        The fitted head.

    Raises:
        ValueError: shapes disagree, or a single class.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    if x.ndim != 2 or x.shape[0] != y.shape[0] or x.shape[1] == 0:
        raise ValueError(f"fit_combiner: x {x.shape} and y {y.shape} do not match")
    if y.min() == y.max():
        raise ValueError("fit_combiner: the labels have a single class")
    mean = x.mean(axis=0)
    scale = np.where(x.std(axis=0) > 1e-9, x.std(axis=0), 1.0)
    z = (x - mean) / scale
    rng = np.random.default_rng(seed)
    d, n = z.shape[1], z.shape[0]
    params = {
        "w1": rng.normal(0.0, 1.0 / np.sqrt(d), (d, hidden)),
        "b1": np.zeros(hidden),
        "w2": rng.normal(0.0, 1.0 / np.sqrt(max(hidden, 1)), hidden) if hidden else np.zeros(d),
        "b2": np.array([np.log(y.mean() / (1 - y.mean()))]),
    }
    m = {k: np.zeros_like(v) for k, v in params.items()}
    v = {k: np.zeros_like(p) for k, p in params.items()}
    lr, beta1, beta2 = 0.02, 0.9, 0.999
    for t in range(1, steps + 1):
        if hidden:
            h = np.tanh(z @ params["w1"] + params["b1"])
            logit = h @ params["w2"] + params["b2"][0]
        else:
            logit = z @ params["w2"] + params["b2"][0]
        g = (1.0 / (1.0 + np.exp(-logit)) - y) / n  # d loss / d logit
        grads = {"b2": np.array([g.sum()])}
        if hidden:
            grads["w2"] = h.T @ g + l2 * params["w2"]
            gh = np.outer(g, params["w2"]) * (1.0 - h * h)
            grads["w1"] = z.T @ gh + l2 * params["w1"]
            grads["b1"] = gh.sum(axis=0)
        else:
            grads["w2"] = z.T @ g + l2 * params["w2"]
            grads["w1"], grads["b1"] = np.zeros_like(params["w1"]), np.zeros_like(params["b1"])
        for k, gk in grads.items():
            m[k] = beta1 * m[k] + (1 - beta1) * gk
            v[k] = beta2 * v[k] + (1 - beta2) * gk * gk
            params[k] = params[k] - lr * (m[k] / (1 - beta1**t)) / (np.sqrt(v[k] / (1 - beta2**t)) + 1e-8)
    return Head(mean, scale, params["w1"], params["b1"], params["w2"], float(params["b2"][0]))
