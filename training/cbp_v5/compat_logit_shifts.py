"""How far the trained query-mode compatibility head moves the mode logits (docs/model.md, "Session 11").

    python training/cbp_v5/compat_logit_shifts.py MODEL.pt [--data data/test] [--batches 8]

Samples training-style batches (4 query rows per scene: the marginal row and 3 conditional ones) from the
data folder's scenes and runs the model twice on each: as trained, and with the head's output layer set to
zero (the model without it; the control). Per conditional row whose target is not the query agent, it
prints the distribution of the largest change of the centred logits (a constant shift over the modes does
not change the mixture).
"""

from __future__ import annotations

import argparse
import copy

import numpy as np
import torch

from cbp_prio.model.data import FeatureArrays
from cbp_prio.model.train import MODEL_INPUT_NAMES, _batch, load_model, to_tensors


def main() -> int:
    """Print the percentiles; exit code 0."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model")
    p.add_argument("--data", default="data/test")
    p.add_argument("--batches", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    model, config, _ = load_model(args.model)
    if not config.model.mode_compat:
        raise SystemExit(f"{args.model}: a model without the compatibility head (ModelConfig.mode_compat)")
    without = copy.deepcopy(model)
    with torch.no_grad():
        without.mode_compat[2].weight.zero_()  # type: ignore[union-attr]
        without.mode_compat[2].bias.zero_()  # type: ignore[union-attr]
    data = FeatureArrays.load(args.data, config.features, progress=False)
    rng = np.random.default_rng(args.seed)
    shifts = []
    for _ in range(args.batches):
        b = to_tensors(_batch(data, rng.integers(0, data.num_scenes, config.train.batch_size), rng, config))
        inputs = [b[k] for k in MODEL_INPUT_NAMES]
        with torch.no_grad():
            a = model(*inputs)[0].logits
            z = without(*inputs)[0].logits
        d = (a - a.mean(-1, keepdim=True)) - (z - z.mean(-1, keepdim=True))  # (B, Q, N, K)
        conditional = (b["query_agent"] >= 0)[:, :, None]  # (B, Q, 1)
        not_self = b["query_agent"][:, :, None] != b["predict_index"][:, None, :]  # (B, Q, N)
        rows = conditional & not_self & (b["predict_valid"][:, None, :] > 0)
        shifts.append(d.abs().amax(-1)[rows].numpy())
    v = np.concatenate(shifts)
    q = np.percentile(v, [50, 90, 99, 100])
    print(f"{v.size} conditional rows: largest centred logit shift per row median {q[0]:.3f}, p90 {q[1]:.3f}, "
          f"p99 {q[2]:.3f}, max {q[3]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
