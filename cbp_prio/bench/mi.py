"""``cbp-prio bench-mi``: speed of the MI estimate, and bias / spread of the KL estimators.

Two modes:

- default: time `cbp_prio.interactivity.mutual_information` (Q queries, N targets, K modes, F steps,
  the default estimator and sample count) side by side with `naive_mutual_information`, the
  python-loop plain Monte Carlo version it replaced, and print both times and their ratio. Run it
  on one core for the reference figure:
  ``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 cbp-prio bench-mi``.
- ``--estimator-table``: for a varied set of GMM pairs (random K, F, mode separation, sigmas, and
  kinds of conditional: slightly reweighted, a subset of the marginal's modes, strongly shifted), compare
  every estimator of `ESTIMATORS` at 16, 64 and 256 samples against a 100,000-sample plain Monte Carlo
  reference, and print a markdown table of mean |bias| and standard deviation (nats).
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

import numpy as np

from cbp_prio.array_types import NDArrayFloat
from cbp_prio.config import FUTURE_STEPS, TOP_MODES
from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.interactivity import (
    DEFAULT_ESTIMATOR,
    DEFAULT_NUM_SAMPLES,
    ESTIMATORS,
    kl_divergence,
    kl_matrix,
    mutual_information,
)

HELP = "time the mutual-information estimate against a python loop, or tabulate KL estimator bias/std"

_T = TypeVar("_T")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's options.

    Args:
        parser: the subcommand's parser.
    """
    parser.add_argument("--queries", type=int, default=TOP_MODES, help="Q, query trajectories")
    parser.add_argument("--targets", type=int, default=64, help="N, target agents")
    parser.add_argument("--modes", type=int, default=16, help="K, modes per prediction")
    parser.add_argument("--steps", type=int, default=FUTURE_STEPS, help="F, future steps")
    parser.add_argument("--samples", type=int, default=DEFAULT_NUM_SAMPLES, help="samples per KL estimate")
    parser.add_argument("--estimator", choices=sorted(ESTIMATORS), default=DEFAULT_ESTIMATOR)
    parser.add_argument(
        "--dtype",
        choices=["float32", "float64"],
        default="float32",
        help="dtype of the benchmark's mixtures (the ONNX runtime returns float32)",
    )
    parser.add_argument("--repeats", type=int, default=30, help="timed repetitions of the vectorised call")
    parser.add_argument("--naive-repeats", type=int, default=3, help="timed repetitions of the python loop")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--estimator-table", action="store_true", help="measure bias / std of the estimators")
    parser.add_argument("--pairs", type=int, default=48, help="GMM pairs in the estimator table")
    parser.add_argument("--trials", type=int, default=32, help="independent estimates per pair and setting")
    parser.add_argument("--reference-samples", type=int, default=100_000, help="plain-MC reference samples")
    parser.add_argument(
        "--table-samples",
        type=lambda s: [int(v) for v in s.split(",")],
        default=[16, 64, 256],
        help="comma-separated sample counts of the table",
    )


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print its results.

    Args:
        args: parsed options (see `add_arguments`).

    Returns:
        Exit code 0.
    """
    rng = np.random.default_rng(args.seed)
    if args.estimator_table:
        print(estimator_table(args.pairs, args.trials, args.table_samples, args.reference_samples, rng))
        return 0
    print(speed_report(args, rng))
    return 0


# ---------------------------------------------------------------------------------------- reference


def naive_mutual_information(
    query_weights: NDArrayFloat,
    conditionals: TrajectoryGMM,
    marginal: TrajectoryGMM,
    num_samples: int,
    rng: np.random.Generator,
) -> NDArrayFloat:
    """The python-loop plain Monte Carlo MI that `mutual_information` replaced (kept as the reference).

    Args:
        query_weights: (Q,) query weights.
        conditionals: (Q, N) conditional predictions.
        marginal: (N,) marginal predictions.
        num_samples: samples per (query, target).
        rng: random generator.

    Returns:
        (N,) MI estimates, nats.
    """
    nq, n = conditionals.batch_shape
    out = np.zeros(n)
    for j in range(n):
        marg = marginal[j]
        for i in range(nq):
            cond = conditionals[i, j]
            x = cond.sample(num_samples, rng)
            out[j] += query_weights[i] * float(np.mean(cond.log_prob(x) - marg.log_prob(x)))
    return out


# ---------------------------------------------------------------------------------------- scenes


def random_marginal(
    batch: tuple[int, ...],
    modes: int,
    steps: int,
    rng: np.random.Generator,
    separation_m: float = 8.0,
    sigma_m: float = 0.8,
) -> TrajectoryGMM:
    """Random, roughly road-like trajectory mixtures (modes fan out from the origin).

    Args:
        batch: batch shape.
        modes: K.
        steps: F.
        rng: random generator.
        separation_m: typical distance between mode end points.
        sigma_m: typical final-step standard deviation.

    Returns:
        Mixtures of batch shape ``batch`` (float64).
    """
    t = np.linspace(1.0 / steps, 1.0, steps)
    end = rng.normal(size=batch + (modes, 1, 2)) * separation_m + np.array([3.0 * separation_m, 0.0])
    bend = rng.normal(size=batch + (modes, 1, 2)) * 0.2 * separation_m
    means = t[:, None] * end + (t * (1.0 - t))[:, None] * bend
    log_sigmas = np.log(sigma_m * (0.2 + t))[:, None] + 0.2 * rng.normal(size=batch + (modes, steps, 2))
    rho = rng.uniform(-0.6, 0.6, size=batch + (modes, steps))
    return TrajectoryGMM(rng.normal(size=batch + (modes,)), means, log_sigmas, rho)


def perturbed(
    g: TrajectoryGMM, rng: np.random.Generator, shift_m: float, logit_scale: float, batch: tuple[int, ...]
) -> TrajectoryGMM:
    """A conditional-like mixture: g with reweighted modes, shifted means and rescaled sigmas.

    Args:
        g: the marginal, batch shape (...).
        rng: random generator.
        shift_m: standard deviation of the end-point shift of each mode.
        logit_scale: standard deviation of the logit perturbation.
        batch: extra leading batch shape of the result (e.g. (Q,)).

    Returns:
        Mixtures of batch shape ``batch + g.batch_shape``.
    """
    shape = batch + g.batch_shape
    k, f = g.num_modes, g.num_steps
    t = np.linspace(1.0 / f, 1.0, f)[:, None]
    logits = g.logits + logit_scale * rng.normal(size=shape + (k,))
    means = g.means + t * rng.normal(size=shape + (k, 1, 2)) * shift_m
    log_sigmas = g.log_sigmas + rng.normal(size=shape + (k, 1, 1)) * 0.15
    return TrajectoryGMM(logits, means, log_sigmas, np.broadcast_to(g.rho, shape + (k, f)))


def _contiguous(g: TrajectoryGMM) -> TrajectoryGMM:
    return TrajectoryGMM(*(np.ascontiguousarray(a) for a in (g.logits, g.means, g.log_sigmas, g.rho)))


def _as_float32(g: TrajectoryGMM) -> TrajectoryGMM:
    return TrajectoryGMM(*(np.ascontiguousarray(a, dtype=np.float32) for a in (g.logits, g.means, g.log_sigmas, g.rho)))


# ---------------------------------------------------------------------------------------- speed


def _time(fn: Callable[[], Any], repeats: int) -> tuple[float, float]:
    """Median wall time and median process CPU time of ``fn`` over ``repeats`` calls, seconds.

    On a shared machine the CPU time (``time.process_time``) leaves out the time the process waited for
    a core; with one thread it is the better measure of the work done. One warm-up call first.
    """
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def speed_report(args: argparse.Namespace, rng: np.random.Generator) -> str:
    """Time the vectorised MI against the naive loop, side by side in one run.

    Args:
        args: parsed options.
        rng: random generator.

    Returns:
        The report text.
    """
    marg64 = random_marginal((args.targets,), args.modes, args.steps, rng)
    cond64 = perturbed(marg64, rng, shift_m=2.0, logit_scale=1.0, batch=(args.queries,))
    if args.dtype == "float32":  # as the ONNX runtime returns them
        marginal, conditionals = _as_float32(marg64), _as_float32(cond64)
    else:
        marginal, conditionals = _contiguous(marg64), _contiguous(cond64)
    w = np.full(args.queries, 1.0 / args.queries)
    s = args.samples
    threads = {v: os.environ.get(v, "unset") for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    lines = [
        f"MI of Q={args.queries} queries x N={args.targets} targets, K={args.modes} modes, "
        f"F={args.steps} steps, "
        f"S={s} samples per (query, target); {args.dtype} inputs",
        "threads: " + ", ".join(f"{k}={v}" for k, v in threads.items()) + f"; numpy {np.__version__}",
        "",
        "| implementation | estimator | wall time per call (ms) | CPU time per call (ms) | ratio (CPU) |",
        "|---|---|---:|---:|---:|",
    ]
    t_naive = _time(lambda: naive_mutual_information(w, conditionals, marginal, s, rng), args.naive_repeats)
    results = []
    for name in [args.estimator] + [e for e in ESTIMATORS if e != args.estimator]:
        t = _time(functools.partial(mutual_information, w, conditionals, marginal, s, rng, name), args.repeats)
        results.append((name, t))
    lines.append(
        f"| naive python loop (`naive_mutual_information`) | mc | {t_naive[0] * 1e3:.1f} | {t_naive[1] * 1e3:.1f} | 1 |"
    )
    for name, t in results:
        tag = " (default)" if name == DEFAULT_ESTIMATOR else ""
        lines.append(
            f"| vectorised `mutual_information` | {name}{tag} | {t[0] * 1e3:.2f} | {t[1] * 1e3:.2f} | "
            f"{t_naive[1] / t[1]:.0f}x faster |"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------- accuracy


def random_pair(rng: np.random.Generator) -> tuple[str, TrajectoryGMM, TrajectoryGMM]:
    """One (conditional-like p, marginal-like q) pair of random size and kind.

    Args:
        rng: random generator.

    Returns:
        The kind (``"reweighted"``: weights and means perturbed a little; ``"subset"``: some of q's
        modes; ``"shifted"``: means moved by 1-3 sigma), p and q (batch shape ()).
    """
    k = int(rng.integers(1, 17))
    f = int(rng.choice([5, 10, 20, 40]))
    sep = float(10 ** rng.uniform(-0.5, 1.2))
    sigma = float(10 ** rng.uniform(-0.7, 0.5))
    q = random_marginal((), k, f, rng, separation_m=sep, sigma_m=sigma)
    kind = str(rng.choice(["reweighted", "subset", "shifted"]))
    if kind == "reweighted":
        p = perturbed(
            q,
            rng,
            shift_m=sigma * float(rng.uniform(0.0, 2.0)),
            logit_scale=float(rng.uniform(0, 2)),
            batch=(),
        )
    elif kind == "subset":
        keep = rng.permutation(k)[: int(rng.integers(1, k + 1))]
        p = perturbed(q, rng, shift_m=0.3 * sigma, logit_scale=0.5, batch=())
        p = TrajectoryGMM(p.logits[keep], p.means[keep], p.log_sigmas[keep], p.rho[keep])
    else:
        p = perturbed(q, rng, shift_m=sigma * float(rng.uniform(1.0, 3.0)), logit_scale=2.0, batch=())
    return kind, p, q


def _progress(items: Iterable[_T], total: int, desc: str) -> Iterator[_T]:
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is optional: plain progress on stderr
        for i, item in enumerate(items):
            print(f"\r{desc}: {i + 1}/{total}", end="", file=sys.stderr, flush=True)
            yield item
        print(file=sys.stderr)
        return
    yield from tqdm(items, total=total, desc=desc)


def reference_kl(p: TrajectoryGMM, q: TrajectoryGMM, num_samples: int, rng: np.random.Generator) -> tuple[float, float]:
    """Plain Monte Carlo KL with many samples, in float64, chunked; and its standard error.

    Args:
        p: batch shape () mixture.
        q: batch shape () mixture.
        num_samples: total samples (split in 20 chunks).
        rng: random generator.

    Returns:
        The estimate and its standard error (from the spread of the chunk means), nats.
    """
    chunks = 20
    size = max(1, num_samples // chunks)
    means = np.array([float(kl_divergence(p, q, size, rng, "mc")) for _ in range(chunks)])
    return float(means.mean()), float(means.std(ddof=1) / np.sqrt(chunks))


def estimator_table(
    pairs: int, trials: int, sample_counts: list[int], reference_samples: int, rng: np.random.Generator
) -> str:
    """Bias and spread of every estimator against a plain-MC reference, as a markdown table.

    For each pair, each estimator and sample count gives ``trials`` independent estimates; bias is
    their mean minus the reference, std their standard deviation. The table reports the mean over
    pairs of |bias| and of std.

    Args:
        pairs: number of random GMM pairs (`random_pair`).
        trials: independent estimates per pair and setting.
        sample_counts: sample counts compared.
        reference_samples: samples of the plain-MC reference.
        rng: random generator.

    Returns:
        The table and a short summary of the pairs, markdown.
    """
    names = list(ESTIMATORS)
    bias = np.zeros((pairs, len(names), len(sample_counts)))
    std = np.zeros_like(bias)
    refs, ref_se, kinds, times = [], [], [], np.zeros((len(names), len(sample_counts)))
    for i in _progress(range(pairs), pairs, "pairs"):
        kind, p, q = random_pair(rng)
        ref, se = reference_kl(p, q, reference_samples, rng)
        refs.append(ref)
        ref_se.append(se)
        kinds.append(kind)
        cond = p.broadcast_to((trials, 1))  # Q = trials rows: independent random numbers per row
        marg = q.broadcast_to((1,))
        for a, name in enumerate(names):
            for b, s in enumerate(sample_counts):
                t0 = time.perf_counter()
                est = kl_matrix(cond, marg, s, rng, name)[:, 0]
                times[a, b] += time.perf_counter() - t0
                bias[i, a, b] = est.mean() - ref
                std[i, a, b] = est.std(ddof=1)
    header = "| estimator | " + " | ".join(f"S={s}: mean abs bias / std" for s in sample_counts) + " |"
    lines = [
        f"{pairs} random GMM pairs ({', '.join(f'{kinds.count(k)} {k}' for k in sorted(set(kinds)))}); "
        f"K in 1..16, F in {{5, 10, 20, 40}}; reference KL: median {np.median(refs):.2f} nats, "
        f"range {min(refs):.2f}..{max(refs):.1f}; reference: {reference_samples} plain-MC samples, "
        f"mean standard error {np.mean(ref_se):.4f} nats; {trials} independent estimates per pair "
        "and setting.",
        "",
        header,
        "|---|" + "---:|" * len(sample_counts),
    ]
    for a, name in enumerate(names):
        cells = [
            f"{np.mean(np.abs(bias[:, a, b])):.4f} / {np.mean(std[:, a, b]):.4f}" for b in range(len(sample_counts))
        ]
        tag = " (default)" if name == DEFAULT_ESTIMATOR else ""
        lines.append(f"| {name}{tag} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Total time per estimator and sample count over all pairs and trials (s): "
        + "; ".join(
            f"{name}: " + ", ".join(f"S={s} {times[a, b]:.2f}" for b, s in enumerate(sample_counts))
            for a, name in enumerate(names)
        ),
    ]
    return "\n".join(lines)
