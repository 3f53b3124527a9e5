"""Closed-loop scores over several training seeds, with 95 % bootstrap intervals (rliable: Agarwal et al. 2021,
"Deep RL at the edge of the statistical precipice"), so that policies trained on a few seeds are compared with
their spread, not by one number each.

A *run* is one trained checkpoint (one training seed) evaluated by ``rl_veteranad.eval.evaluate``: its list of
``envs.metrics.EpisodeRecord``.  A *task* is one test episode, a (scenario, seed) pair, and every run of every
compared policy must drive the same tasks (``TaskMismatchError`` otherwise).  A metric's scores form a matrix
(runs, tasks), one per-episode score per cell.  The tasks are the episodes, not the four scenarios: each test
seed is its own draw of traffic, the metrics are means of per-episode outcomes, and four tasks would be too few
to resample.

The bootstrap is rliable's stratified one over both axes (``rliable.library.get_interval_estimates`` with
``task_bootstrap``): each repetition draws the tasks with replacement and, within each drawn task (the
stratum), the runs with replacement.  A 95 % interval so covers two sources of chance: which training seeds were
run and which test episodes were drawn.  With one run per policy there is nothing to draw among the runs: the
interval then comes from the episodes alone and says how far the score of that one checkpoint could move on
other test seeds, nothing about how another training seed would do.

Per-episode scores, by the keys of ``envs.metrics.aggregate`` (``EPISODE_METRICS``):

- ``sr``: 1 for a success (``envs.metrics.is_success``), else 0; ``ds``: the episode's driving score;
- ``pdms``, ``comfort``: the episode's mean per-step PDMS and comfort score C, 0 for an episode that failed
  before its first step (``envs.metrics`` leaves such an episode out of its per-step means; here every task needs
  a score, and a planner that broke down has not driven);
- ``off_road_rate``, ``at_fault_collision_rate``: 1 for an episode that left the road / had an at-fault
  collision, else 0; lower is better.

Each is aggregated as the mean and as the IQM (interquartile mean: the mean of the middle half of all runs' and
tasks' scores, which a far-off run or episode moves little).  On the 0/1 outcomes (SR, off-road, at-fault) the
IQM is the mean clipped and rescaled, ``clip((mean - 0.25) / 0.5, 0, 1)``, so the mean is the one to read there.
``probability_of_improvement`` compares two policies on one metric: the chance that a run of one does better on
a test episode than a run of the other.  The aggregates and that probability are rliable's
(``rliable.metrics.aggregate_mean``, ``aggregate_iqm``, ``probability_of_improvement``), computed for every
metric, or every pair of runs, at once: rliable's own, one metric or one Mann-Whitney test per task at a time,
made a bootstrap take minutes (tests/test_intervals.py checks that both agree).  Every estimate takes ``reps``
(bootstrap repetitions, ``DEFAULT_REPS``) and ``seed``: the same inputs give the same intervals.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable, Iterator, Mapping, Sequence

import numpy as np
from rliable import library as rliable_library

from envs.metrics import EpisodeRecord, episode_driving_score, is_success

# 5,000 bootstrap repetitions: the intervals of 3 runs x 200 episodes (six metrics, four scenarios and overall)
# and one probability of improvement take 1.6 s on this machine's shared cores, and the bounds move by 0.002 at
# most between bootstrap seeds (0.005 at 2,000); rliable's default of 50,000 takes over ten times as long
DEFAULT_REPS = 5000
CONFIDENCE = 0.95
OVERALL = "overall"

Task = tuple[str, int]  # (scenario, seed): one test episode


class TaskMismatchError(ValueError):
    """Runs compared with each other drove different test episodes."""


@dataclasses.dataclass(frozen=True)
class EpisodeMetric:
    score: Callable[[EpisodeRecord], float]
    higher_is_better: bool


def _success(record: EpisodeRecord) -> float:
    return float(is_success(record))


def _pdms(record: EpisodeRecord) -> float:
    return 0.0 if record.pdms is None else record.pdms


def _comfort(record: EpisodeRecord) -> float:
    return 0.0 if record.comfort is None else record.comfort


def _off_road(record: EpisodeRecord) -> float:
    return float(record.off_road)


def _at_fault_collision(record: EpisodeRecord) -> float:
    return float(record.at_fault_vehicle_collisions + record.static_collisions > 0)


EPISODE_METRICS: dict[str, EpisodeMetric] = {
    "sr": EpisodeMetric(_success, higher_is_better=True),
    "ds": EpisodeMetric(episode_driving_score, higher_is_better=True),
    "pdms": EpisodeMetric(_pdms, higher_is_better=True),
    "off_road_rate": EpisodeMetric(_off_road, higher_is_better=False),
    "at_fault_collision_rate": EpisodeMetric(_at_fault_collision, higher_is_better=False),
    "comfort": EpisodeMetric(_comfort, higher_is_better=True),
}


@dataclasses.dataclass(frozen=True)
class Estimate:
    """A point estimate and its bootstrap interval [low, high]."""

    point: float
    low: float
    high: float


@dataclasses.dataclass(frozen=True)
class MetricEstimates:
    mean: Estimate
    iqm: Estimate


def episode_metric(name: str) -> EpisodeMetric:
    if name not in EPISODE_METRICS:
        raise ValueError(f"unknown metric {name!r}; one of {list(EPISODE_METRICS)}")
    return EPISODE_METRICS[name]


# ------------------------------------------------------------------ tasks and scores
def run_tasks(runs: Sequence[Sequence[EpisodeRecord]]) -> list[Task]:
    """The test episodes that every run drove, in the first run's order; ValueError for no runs, an empty run or
    an episode driven twice in one run, TaskMismatchError where runs drove different episodes."""
    if not runs:
        raise ValueError("no runs: give one list of EpisodeRecords per training seed")
    tasks = [(record.scenario, record.seed) for record in runs[0]]
    for index, run in enumerate(runs):
        own = [(record.scenario, record.seed) for record in run]
        if not own:
            raise ValueError(f"run {index} has no episodes")
        if len(set(own)) != len(own):
            twice = next(task for task in own if own.count(task) > 1)
            raise ValueError(f"run {index} drove test episode {twice} (scenario, seed) more than once")
        _check_same_tasks(tasks, own, f"run {index}", "run 0")
    return tasks


def _check_same_tasks(reference: Sequence[Task], tasks: Sequence[Task], which: str, against: str) -> None:
    lacks, extra = sorted(set(reference) - set(tasks)), sorted(set(tasks) - set(reference))
    if lacks or extra:
        raise TaskMismatchError(
            f"{which} did not drive the test episodes (scenario, seed) that {against} drove: it lacks "
            f"{len(lacks)} {lacks[:3]} and has {len(extra)} more {extra[:3]}; evaluate every run on the same "
            "scenarios and seeds")


def score_matrix(runs: Sequence[Sequence[EpisodeRecord]], metric: str, tasks: Sequence[Task]) -> np.ndarray:
    """(runs, tasks): each run's per-episode score of ``metric`` (a key of ``EPISODE_METRICS``) on ``tasks``."""
    score = episode_metric(metric).score
    by_task = [{(record.scenario, record.seed): record for record in run} for run in runs]
    return np.array([[score(records[task]) for task in tasks] for records in by_task], dtype=float)


# ------------------------------------------------------------------ the bootstrap
@contextlib.contextmanager
def _seeded_global_rng(seed: int) -> Iterator[None]:
    """numpy's global generator seeded for the block and restored after it.  rliable's bootstraps draw their
    indices with ``np.random.choice`` (``StratifiedBootstrap.update_indices``); the ``random_state`` they take is
    handed to arch and never used for those draws, so seeding the global generator is what makes them repeat."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def aggregate_mean(scores: np.ndarray) -> np.ndarray:
    """``rliable.metrics.aggregate_mean`` of each metric of ``scores`` (runs, tasks, metrics) at once."""
    return scores.mean(axis=(0, 1))


def aggregate_iqm(scores: np.ndarray) -> np.ndarray:
    """``rliable.metrics.aggregate_iqm`` (scipy's 25 % trimmed mean of all runs' and tasks' scores) of each metric
    of ``scores`` (runs, tasks, metrics) at once, by scipy's cut: rliable's, one metric at a time through scipy's
    argument checks, took four fifths of a bootstrap's time."""
    flat = scores.reshape(-1, scores.shape[-1])
    cut = int(0.25 * len(flat))
    return np.sort(flat, axis=0)[cut:len(flat) - cut].mean(axis=0)


def _mean_and_iqm(scores: np.ndarray) -> np.ndarray:
    """scores (runs, tasks, metrics) -> every metric's mean, then every metric's IQM."""
    return np.concatenate([aggregate_mean(scores), aggregate_iqm(scores)])


def interval_estimates(runs: Sequence[Sequence[EpisodeRecord]], reps: int = DEFAULT_REPS,
                       seed: int = 0) -> dict[str, dict[str, MetricEstimates]]:
    """``{scope: {metric: MetricEstimates}}`` of one policy's ``runs`` (one list of records per training seed),
    the scopes each scenario (in the order the first run drove them) and ``"overall"`` (all test episodes), the
    metrics those of ``EPISODE_METRICS``: the mean and the IQM with their 95 % intervals from ``reps`` bootstrap
    repetitions seeded by ``seed`` (the same inputs give the same intervals)."""
    tasks = run_tasks(runs)
    names = list(EPISODE_METRICS)
    # every metric in one bootstrap: the runs are drawn per cell, so each metric's interval is that of its own
    # bootstrap (the tasks drawn are shared), for the cost of one
    scores = np.stack([score_matrix(runs, name, tasks) for name in names], axis=-1)
    scopes = {scenario: [i for i, (own, _) in enumerate(tasks) if own == scenario]
              for scenario in dict.fromkeys(scenario for scenario, _ in tasks)}
    scopes[OVERALL] = list(range(len(tasks)))
    with _seeded_global_rng(seed):
        points, intervals = rliable_library.get_interval_estimates(
            {scope: scores[:, columns] for scope, columns in scopes.items()}, _mean_and_iqm, task_bootstrap=True,
            reps=reps, confidence_interval_size=CONFIDENCE)
    count = len(names)
    return {scope: {name: MetricEstimates(
        mean=Estimate(float(points[scope][k]), *map(float, intervals[scope][:, k])),
        iqm=Estimate(float(points[scope][count + k]), *map(float, intervals[scope][:, count + k])))
        for k, name in enumerate(names)} for scope in scopes}


def improvement_probability(scores_x: np.ndarray, scores_y: np.ndarray) -> float:
    """``rliable.metrics.probability_of_improvement``, counted at once over every pair of runs: per task the
    probability that a run of X scores above a run of Y (a tie counts a half), averaged over the tasks.  rliable's
    runs one Mann-Whitney U test per task, some 0.1 s for 200 tasks, which a bootstrap repeats thousands of times."""
    above = scores_x[:, None, :] > scores_y[None, :, :]
    tied = scores_x[:, None, :] == scores_y[None, :, :]
    return float(np.mean(above + 0.5 * tied))


def probability_of_improvement(runs_x: Sequence[Sequence[EpisodeRecord]], runs_y: Sequence[Sequence[EpisodeRecord]],
                               metric: str = "sr", reps: int = DEFAULT_REPS, seed: int = 0) -> Estimate:
    """P(X improves on Y) on ``metric``, with its 95 % interval: the probability that a run of policy X does better
    than a run of policy Y on a test episode, averaged over the episodes (rliable's probability of improvement),
    "better" being lower for a lower-is-better metric (off-road, at-fault).  0.5 is no difference; 1 is X better
    on every episode.  Both policies' runs must drive the same test episodes; their numbers of runs may differ.

    The bootstrap draws the test episodes once for both policies (they are paired: the same traffic) and, within
    each, the runs of each policy from its own runs (rliable's stratified bootstrap over tasks and runs)."""
    tasks = run_tasks(runs_x)
    _check_same_tasks(tasks, run_tasks(runs_y), "policy Y's runs", "policy X's runs")
    sign = 1.0 if episode_metric(metric).higher_is_better else -1.0  # lower is better: X improves by scoring below
    scores_x, scores_y = (sign * score_matrix(runs, metric, tasks) for runs in (runs_x, runs_y))
    runs_of_x, runs_of_y = len(runs_x), len(runs_y)
    # One (runs, tasks, 2) array, so that one draw of tasks serves both policies.  Its run axis holds each policy's
    # runs repeated to the least common multiple of the two counts: a run drawn uniformly from it is a uniform draw
    # from that policy's own runs, and taking the first runs_of_x (runs_of_y) draws keeps each policy's sample size.
    common = math.lcm(runs_of_x, runs_of_y)
    paired = np.stack([np.tile(scores_x, (common // runs_of_x, 1)), np.tile(scores_y, (common // runs_of_y, 1))],
                      axis=-1)

    def improvement(scores: np.ndarray) -> np.ndarray:
        return np.array([improvement_probability(scores[:runs_of_x, :, 0], scores[:runs_of_y, :, 1])])

    with _seeded_global_rng(seed):
        points, intervals = rliable_library.get_interval_estimates(
            {metric: paired}, improvement, task_bootstrap=True, reps=reps, confidence_interval_size=CONFIDENCE)
    return Estimate(float(points[metric][0]), *map(float, intervals[metric][:, 0]))


def mean_over_runs(scores: np.ndarray, reps: int = DEFAULT_REPS,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mean over runs of each column of ``scores`` (runs, points: a learning curve per run) and its 95 %
    interval, (mean, low, high) of shape (points,): rliable's stratified bootstrap over the runs, each point its
    own stratum (the points are not drawn), so the band covers which training seeds were run only."""
    with _seeded_global_rng(seed):
        points, intervals = rliable_library.get_interval_estimates(
            {"curve": scores}, lambda drawn: np.mean(drawn, axis=0), reps=reps, confidence_interval_size=CONFIDENCE)
    return points["curve"], intervals["curve"][0], intervals["curve"][1]


def records_from_json(episodes: Sequence[Mapping]) -> list[EpisodeRecord]:
    """``EpisodeRecord``s from metrics.json's ``episodes``; a field this revision of ``envs.metrics`` does not
    know (the record was written by another) is left out, as none of the scores here reads it."""
    known = {field.name for field in dataclasses.fields(EpisodeRecord)}
    return [EpisodeRecord(**{key: value for key, value in episode.items() if key in known}) for episode in episodes]
