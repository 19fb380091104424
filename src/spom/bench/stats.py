"""Statistics of two rows on the same test episodes, seed k against seed k: McNemar pooled over
seeds (spom.metrics.mcnemar) and a paired bootstrap CI of the accuracy difference, both of which
hold the trained models fixed, and Welch's t-test on the per-seed accuracies, which does not.

The first two say whether these models differ on these episodes. Whether two recipes differ is
the third's question: a recipe's seeds spread, and on held-out splits the spread is large (two
runs of one recipe, seeds 0-2 and 3-5, differed by 16 points on unseen tasks at McNemar p 7e-11;
README "Seeds, not only episodes"), so a McNemar p alone overstates a recipe's gain."""

from __future__ import annotations

import numpy as np

from spom.errors import SpomError
from spom.metrics import mcnemar, seed_test

N_BOOT = 2000
BOOT_SEED = 0


def paired_bootstrap_ci(correct_a, correct_b, n_boot: int = N_BOOT, seed: int = BOOT_SEED,
                        level: float = 0.95) -> dict:
    """correct_a / correct_b: seeds × episodes booleans (the same episodes, the same seeds in the
    same order). Test episodes are resampled with replacement (the same draw for every seed and
    both rows, so the pairing is kept); each draw's statistic is the mean over seeds of
    accuracy(a) − accuracy(b). Percentile interval; the fixed seed makes it reproducible."""
    a = np.atleast_2d(np.asarray(correct_a, dtype=float))
    b = np.atleast_2d(np.asarray(correct_b, dtype=float))
    if a.shape != b.shape or a.shape[1] == 0:
        raise SpomError(f"paired bootstrap: rows differ in shape ({a.shape} and {b.shape})")
    diff = (a - b).mean(axis=0)  # per episode, averaged over seeds: the statistic is linear
    rng = np.random.default_rng(seed)
    n = diff.shape[0]
    draws = diff[rng.integers(0, n, (n_boot, n))].mean(axis=1)
    lo, hi = np.percentile(draws, [100 * (1 - level) / 2, 100 * (1 + level) / 2])
    return {"difference": float(diff.mean()), "ci95": [float(lo), float(hi)], "n_boot": n_boot, "seed": seed}


def paired(correct_a, correct_b) -> dict:
    """The three tests of row a against row b: McNemar on the pooled (seed, episode) pairs, the
    bootstrap CI of the accuracy difference a − b, and Welch's test over the seeds."""
    a = np.atleast_2d(np.asarray(correct_a, dtype=bool))
    b = np.atleast_2d(np.asarray(correct_b, dtype=bool))
    return {"mcnemar": mcnemar(a.reshape(-1), b.reshape(-1)), "bootstrap": paired_bootstrap_ci(a, b),
            "seeds": seed_test(a, b)}
