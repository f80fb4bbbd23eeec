"""What the statistics a run logs are, by the prefix of their names, and so how they combine: over the steps of
one iteration (``train/logger.py``) and over the ranks of a multi-GPU run (``merge_rank_stats``). Each rule is
written here once, so that the two cannot drift apart.

    termination/*              counts: summed over the steps, and over the ranks
    stage_reached/*, success   shares of the episodes that finished: weighted by how many finished (at each step,
                               on each rank)
    episode/return, /length    means over the episodes that finished: weighted by them over the ranks
    anything else (reward/*)   means over the steps, and over the ranks (but the few below)
"""

from __future__ import annotations

from collections.abc import Sequence

EPISODES_FINISHED = "episode/finished"
"""The episodes that finished in the iteration: the weight of the per-episode statistics."""
SUMMED_OVER_RANKS = (EPISODES_FINISHED, "perf/steps_per_s", "robustness/nonfinite_obs", "robustness/nonfinite_reward")
SLOWEST_RANK = ("perf/collection_s", "perf/learn_s")
"""Timings: the iteration waits for the slowest rank."""
RANK_0 = (
    "perf/eta_s",
    "perf/env_steps",
    "policy/learning_rate",
    "policy/critic_learning_rate",
    "policy/entropy_coef",
    "policy/mean_std",
)
"""The schedules (the same on every rank) and the global counters."""


def is_count(key: str) -> bool:
    """A count of events (episode ends by cause): summed, never averaged."""
    return key.startswith("termination/")


def is_episode_share(key: str) -> bool:
    """A share of the episodes that finished (a stage reached, success)."""
    return key.startswith("stage_reached/") or key == "success"


def is_per_episode(key: str) -> bool:
    """A statistic over the episodes that finished: their shares, and their mean return and length."""
    return key in ("episode/return", "episode/length") or is_episode_share(key)


def merge_rank_stats(per_rank: Sequence[dict[str, float]]) -> dict[str, float]:
    """One iteration's statistics of all ranks as one dict: counts and throughput add up, timings take the
    slowest rank, per-episode statistics are weighted by the episodes each rank finished, the schedules (identical
    on every rank) and the global counters are rank 0's, anything else is the mean over the ranks that have it."""
    if len(per_rank) == 1:
        return dict(per_rank[0])
    keys = list(dict.fromkeys(k for stats in per_rank for k in stats))
    out: dict[str, float] = {}
    for key in keys:
        have = [s for s in per_rank if key in s]
        values = [s[key] for s in have]
        if key in SUMMED_OVER_RANKS or is_count(key):
            out[key] = sum(values)
        elif key in SLOWEST_RANK:
            out[key] = max(values)
        elif key in RANK_0 and key in per_rank[0]:
            out[key] = per_rank[0][key]
        elif is_per_episode(key) and sum(s.get(EPISODES_FINISHED, 0.0) for s in have) > 0:
            weights = [s.get(EPISODES_FINISHED, 0.0) for s in have]
            out[key] = sum(w * v for w, v in zip(weights, values, strict=True)) / sum(weights)
        else:
            out[key] = sum(values) / len(values)
    return out
