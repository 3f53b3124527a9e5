"""Closed-loop driving metrics (Bench2Drive / CARLA-leaderboard style, docs/design.md section 5).

An episode is summarized once, from the env's per-step ``info`` scores, into an
:class:`EpisodeRecord`; every metric below is a function of a list of records,
so it can be recomputed from a saved ``metrics.json`` without the simulator.

- RC (route completion): the route fraction done when the episode ended, 1 for
  a completed route.  Leaving the road ends the route, so an off-road episode
  keeps the RC it had.
- DS (driving score) per episode: RC x 0.60^(at-fault vehicle collisions) x
  0.65^(static collisions); the benchmark DS is its mean over episodes.
- SR (success rate): the fraction of episodes that completed the route with no
  at-fault collision, no off-road and no failure (an episode a lane departure
  ended has not completed it).
- A *failed* episode (the policy raised or produced an invalid plan) keeps the
  RC it reached, so RC still says how far the planner got, but scores DS 0 and
  SR 0: a planner that breaks down has not driven the route.
- Per-step scores (PDMS and its sub-scores) and planning latency are averaged
  within each episode, then over the episodes that have at least one step.

Episodes end at the first collision or off-road (the env terminates), so each
collision count of a record is 0 or 1.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

# per-step scores averaged within an episode; each is a field of EpisodeRecord and of the env's step info
STEP_SCORES = ("pdms", "nc", "dac", "ep", "ttc", "comfort")


@dataclasses.dataclass(frozen=True)
class ClosedLoopMetricsConfig:
    vehicle_collision_penalty: float = 0.60  # [-] DS factor per at-fault collision with a vehicle
    static_collision_penalty: float = 0.65  # [-] DS factor per at-fault collision with a static object
    meters_per_km: float = 1000.0  # [m/km] for the collision rate per km


@dataclasses.dataclass
class EpisodeRecord:
    """One closed-loop episode; every field is a JSON/CSV scalar."""

    policy: str
    scenario: str
    seed: int
    steps: int  # policy steps (plans) executed
    duration: float  # [s] simulated time
    route_completion: float  # [0, 1] route fraction done at the end
    completed: bool  # the route was completed
    distance: float  # [m] driven
    at_fault_vehicle_collisions: int
    static_collisions: int
    collisions_not_at_fault: int
    off_road: bool
    timed_out: bool  # the time limit ended the episode before the route was completed
    mean_speed: float  # [m/s] distance / duration
    comfort_violations: int  # steps whose comfort score is 0
    pdms: float | None  # per-step means; None when the episode failed before its first step
    nc: float | None
    dac: float | None
    ep: float | None
    ttc: float | None
    comfort: float | None
    planning_latency_ms: float | None  # [ms] mean wall time of one successful ``act`` call
    failure: str | None = None  # why the episode failed (policy exception, invalid plan); None if it ran to its end
    lane_departure: bool = False  # a lane departure ended it (env config lane_departure.terminate; False in records
                                  # written before it existed)

    @property
    def collisions(self) -> int:
        return self.at_fault_vehicle_collisions + self.static_collisions + self.collisions_not_at_fault


def episode_record(policy: str, scenario: str, seed: int, step_infos: Sequence[dict], duration: float,
                   timed_out: bool, latencies_s: Sequence[float], failure: str | None) -> EpisodeRecord:
    """Summarize the env's per-step ``info`` dicts (``envs.driving_env.STEP_INFO_FIELDS``) of one episode."""

    def ever(field: str) -> bool:
        return any(bool(info[field]) for info in step_infos)

    def step_mean(field: str) -> float | None:
        return float(np.mean([info[field] for info in step_infos])) if step_infos else None

    completed = ever("route_completed")
    at_fault_static = ever("static_collision")
    at_fault_vehicle = ever("at_fault_collision") and not at_fault_static
    distance = float(sum(float(info["distance"]) for info in step_infos))
    return EpisodeRecord(
        policy=policy,
        scenario=scenario,
        seed=seed,
        steps=len(step_infos),
        duration=float(duration),
        route_completion=float(step_infos[-1]["route_progress"]) if step_infos else 0.0,
        completed=completed,
        distance=distance,
        at_fault_vehicle_collisions=int(at_fault_vehicle),
        static_collisions=int(at_fault_static),
        collisions_not_at_fault=int(ever("collision") and not ever("at_fault_collision")),
        off_road=ever("off_road"),
        lane_departure=ever("lane_departure"),
        timed_out=timed_out,
        mean_speed=distance / duration if duration > 0 else 0.0,
        comfort_violations=sum(float(info["comfort"]) == 0.0 for info in step_infos),
        **{name: step_mean(name) for name in STEP_SCORES},
        planning_latency_ms=1000.0 * float(np.mean(latencies_s)) if len(latencies_s) else None,
        failure=failure,
    )


# ------------------------------------------------------------------ metrics
def route_completion(records: Sequence[EpisodeRecord]) -> float:
    """RC: mean route completion."""
    return float(np.mean([r.route_completion for r in records]))


def episode_driving_score(record: EpisodeRecord, config: ClosedLoopMetricsConfig = ClosedLoopMetricsConfig()) -> float:
    if record.failure is not None:
        return 0.0
    return (record.route_completion
            * config.vehicle_collision_penalty ** record.at_fault_vehicle_collisions
            * config.static_collision_penalty ** record.static_collisions)


def driving_score(records: Sequence[EpisodeRecord], config: ClosedLoopMetricsConfig = ClosedLoopMetricsConfig()) -> float:
    """DS: mean over episodes of RC x infraction penalties."""
    return float(np.mean([episode_driving_score(r, config) for r in records]))


def is_success(record: EpisodeRecord) -> bool:
    return (record.completed and record.at_fault_vehicle_collisions == 0 and record.static_collisions == 0
            and not record.off_road and record.failure is None)


def success_rate(records: Sequence[EpisodeRecord]) -> float:
    """SR: fraction of episodes that completed the route with no infraction and no failure."""
    return float(np.mean([is_success(r) for r in records]))


def at_fault_collision_rate(records: Sequence[EpisodeRecord]) -> float:
    """Fraction of episodes with an at-fault collision (vehicle or static)."""
    return float(np.mean([r.at_fault_vehicle_collisions + r.static_collisions > 0 for r in records]))


def collision_rate_per_km(records: Sequence[EpisodeRecord],
                          config: ClosedLoopMetricsConfig = ClosedLoopMetricsConfig()) -> float | None:
    """All collisions (at fault or not) per km driven; None when nothing was driven."""
    km = sum(r.distance for r in records) / config.meters_per_km
    return sum(r.collisions for r in records) / km if km > 0 else None


def off_road_rate(records: Sequence[EpisodeRecord]) -> float:
    return float(np.mean([r.off_road for r in records]))


def lane_departure_rate(records: Sequence[EpisodeRecord]) -> float:
    return float(np.mean([r.lane_departure for r in records]))


def mean_speed(records: Sequence[EpisodeRecord]) -> float:
    """[m/s] mean over episodes of each episode's distance / duration."""
    return float(np.mean([r.mean_speed for r in records]))


def comfort_violations_per_episode(records: Sequence[EpisodeRecord]) -> float:
    return float(np.mean([r.comfort_violations for r in records]))


def _mean_where_defined(values: Sequence[float | None]) -> float | None:
    defined = [v for v in values if v is not None]
    return float(np.mean(defined)) if defined else None


def mean_step_score(records: Sequence[EpisodeRecord], score: str) -> float | None:
    """Closed-loop per-step PDMS (or one of its sub-scores ``STEP_SCORES``), mean of the episode means."""
    return _mean_where_defined([getattr(r, score) for r in records])


def planning_latency_ms(records: Sequence[EpisodeRecord]) -> float | None:
    """[ms] mean of the episodes' mean ``act`` wall time."""
    return _mean_where_defined([r.planning_latency_ms for r in records])


def aggregate(records: Sequence[EpisodeRecord], config: ClosedLoopMetricsConfig = ClosedLoopMetricsConfig()) -> dict:
    """Every metric over ``records`` (one scenario, or all of them for the overall row)."""
    return {
        "rc": route_completion(records),
        "ds": driving_score(records, config),
        "sr": success_rate(records),
        "at_fault_collision_rate": at_fault_collision_rate(records),
        "off_road_rate": off_road_rate(records),
        "lane_departure_rate": lane_departure_rate(records),
        "collisions_per_km": collision_rate_per_km(records, config),
        "mean_speed": mean_speed(records),
        "comfort_violations_per_episode": comfort_violations_per_episode(records),
        **{score: mean_step_score(records, score) for score in STEP_SCORES},
        "planning_latency_ms": planning_latency_ms(records),
        "episodes": len(records),
        "failed_episodes": sum(r.failure is not None for r in records),
    }


def summarize(records: Sequence[EpisodeRecord], config: ClosedLoopMetricsConfig = ClosedLoopMetricsConfig()) -> dict:
    """``{policy: {scenario: metrics, ..., "overall": metrics}}``, in the order the records come."""
    summary: dict[str, dict] = {}
    for policy in dict.fromkeys(r.policy for r in records):
        mine = [r for r in records if r.policy == policy]
        summary[policy] = {
            scenario: aggregate([r for r in mine if r.scenario == scenario], config)
            for scenario in dict.fromkeys(r.scenario for r in mine)
        }
        summary[policy]["overall"] = aggregate(mine, config)
    return summary


# ------------------------------------------------------------------ the table
# the closed-loop report (rl_veteranad.common.tables.policy_scenario_table): header, aggregate key, format
REPORT_COLUMNS = (
    ("RC", "rc", "{:.3f}"),
    ("DS", "ds", "{:.3f}"),
    ("SR", "sr", "{:.3f}"),
    ("at-fault %", "at_fault_collision_rate", "{:.1%}"),
    ("off-road %", "off_road_rate", "{:.1%}"),
    ("coll/km", "collisions_per_km", "{:.2f}"),
    ("speed", "mean_speed", "{:.1f}"),
    ("comfort viol.", "comfort_violations_per_episode", "{:.2f}"),
    ("PDMS", "pdms", "{:.3f}"),
    ("NC", "nc", "{:.3f}"),
    ("DAC", "dac", "{:.3f}"),
    ("EP", "ep", "{:.3f}"),
    ("TTC", "ttc", "{:.3f}"),
    ("C", "comfort", "{:.3f}"),
    ("latency ms", "planning_latency_ms", "{:.2f}"),
    ("episodes", "episodes", "{}"),
)

