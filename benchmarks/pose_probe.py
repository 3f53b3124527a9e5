"""Does the frozen perception see where the ego is on its road?  A linear probe of the planner's features.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/pose_probe.py results/issue14_default_pretrain/imitation.pt \
        --episodes 8

The refinement that closed loop needs corrects the ego's lateral offset and heading error to its route
(the oracle diagnostic of docs/experiments.md).  A planner can learn that correction only from features that
carry those errors.  This drives ``--episodes`` val-seed episodes per scenario with the checkpoint (argmax mode,
mean refinement), records at every step the pose errors the simulator knows (``pose_errors``: the signed lateral
offset and heading error to the nearest lane, the route's heading 20 m ahead) and
what the planner computed (the scene feature, and F_BEV's cells around the ego), then fits a ridge regression
(scikit-learn's RidgeCV, its strength chosen by cross-validation over whole episodes) from each feature set to
each pose error on the episodes of the first 75 % of the seeds (at least one held out) and prints R^2 and the
RMSE on the rest, beside the error's own spread, scenario by scenario.  R^2 near 0 or below: a linear read-out
of the features does not find it.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np
import torch
from scipy.linalg import LinAlgWarning
from sklearn.linear_model import RidgeCV
from sklearn.model_selection import GroupKFold
from sklearn.metrics import r2_score

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.frames import wrap_angle  # noqa: E402
from envs.rollout import EpisodeRunner, EpisodeTask  # noqa: E402
from envs.scenarios import SCENARIOS, resolve_env_configs, scenario_seeds  # noqa: E402
from policies.checkpoint_policy import CheckpointPolicy  # noqa: E402
from policies.veteranad_actor.actor import run_planner  # noqa: E402

# what is probed (pose_errors' order): name -> its unit
TARGETS = {"lateral offset": "m", "heading error": "rad", "route heading 20 m ahead": "rad"}
BEV_BEHIND, BEV_AHEAD, BEV_SIDE = 4.0, 16.0, 8.0  # [m] the F_BEV cells kept around the ego


def pose_errors(env) -> np.ndarray:
    """The ego's signed lateral offset [m] and heading error [rad] to its nearest lane (highway-env's
    ``vehicle.lane``, which follows a lane change), and the route's heading 20 m ahead of the ego's route position,
    relative to the ego's heading [rad]."""
    ego = env.vehicle
    longitudinal, lateral = ego.lane.local_coordinates(ego.position)
    _, ahead = env.route.pose_at(np.array([env.route_s + 20.0]))
    return np.array([lateral, wrap_angle(ego.heading - ego.lane.heading_at(longitudinal)),
                     wrap_angle(float(ahead[0]) - ego.heading)])


class RecordingPolicy(CheckpointPolicy):
    """The checkpoint's deterministic policy, also keeping each step's features and the simulator's pose errors."""

    def __init__(self, path: str):
        super().__init__(path)
        bev = self.model.cfg.bev
        column = lambda metres, low: int(round((metres - low) / bev.resolution))  # noqa: E731
        self.bev_window = (slice(column(-BEV_BEHIND, bev.x_min), column(BEV_AHEAD, bev.x_min)),
                           slice(column(-BEV_SIDE, bev.y_min), column(BEV_SIDE, bev.y_min)))
        self.rows: list[dict[str, np.ndarray]] = []

    @torch.no_grad()
    def act(self, observation: dict, env=None) -> np.ndarray:
        out = run_planner(self.model, *(torch.as_tensor(np.asarray(observation[k]))[None] for k in self.keys),
                          with_scene=True)
        self.rows.append({"scene_feature": out["scene_feature"][0].numpy(),
                          "F_BEV around the ego": out["F_BEV"][0][:, self.bev_window[0], self.bev_window[1]]
                          .flatten().numpy(),
                          "pose": pose_errors(env)})
        return super().act(observation, env)


def drive(checkpoint: str, scenarios: list[str], episodes: int
          ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """The recorded steps (feature set -> (N, D), "pose" -> (N, P)), each step's seed index within its scenario
    and its episode (unique over the scenarios)."""
    configs = resolve_env_configs(scenarios, {})
    policy = RecordingPolicy(checkpoint)
    runner = EpisodeRunner({}, lambda spec: policy)
    index_of, episode_of = [], []
    for number, scenario in enumerate(scenarios):
        for index, seed in enumerate(scenario_seeds(configs[scenario], "val", episodes)):
            before = len(policy.rows)
            runner.run(EpisodeTask(checkpoint, scenario, int(seed)))
            index_of += [index] * (len(policy.rows) - before)
            episode_of += [number * episodes + index] * (len(policy.rows) - before)
    runner.close()
    return ({k: np.stack([row[k] for row in policy.rows]) for k in policy.rows[0]}, np.array(index_of),
            np.array(episode_of))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--episodes", type=int, default=8, help="val episodes per scenario (default: %(default)s)")
    parser.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=list(SCENARIOS))
    parser.add_argument("--steps", type=Path, help="an .npz of the recorded steps: read if it exists (no driving), "
                        "else written after the drive")
    args = parser.parse_args()
    if args.episodes < 3:
        parser.error(f"--episodes {args.episodes}: the probe holds out whole episodes and chooses the ridge's "
                     "strength by cross-validation over at least two more, so it needs at least 3")
    torch.set_num_threads(1)
    # F_BEV's 5,120 columns outnumber the steps: the weakest ridges are ill-conditioned, and cross-validation
    # rejects them; the solver's warning for each would drown the table
    warnings.filterwarnings("ignore", category=LinAlgWarning)
    if args.steps is not None and args.steps.exists():
        stored = dict(np.load(args.steps))
        index, episode = stored.pop("index"), stored.pop("episode")
        recorded = stored
    else:
        recorded, index, episode = drive(args.checkpoint, args.scenarios, args.episodes)
        if args.steps is not None:
            np.savez(args.steps, index=index, episode=episode, **recorded)
    held_out = index >= min(max(round(0.75 * args.episodes), 1), args.episodes - 1)
    print(f"{args.checkpoint}: {len(episode)} steps of {args.episodes} val episodes per scenario; each scenario "
          f"fitted on its first {args.episodes - len(set(index[held_out]))} seeds' episodes, scored on the rest")
    print("\n| scenario | pose error | its std | feature set | held-out R^2 | held-out RMSE | steps fitted / held out |"
          "\n|---|---|---:|---|---:|---:|---:|")
    for number, scenario in enumerate(args.scenarios):
        fit = (episode // args.episodes == number) & ~held_out
        test = (episode // args.episodes == number) & held_out
        # the ridge's strength by cross-validation over whole episodes: a step's neighbours are nearly the same
        # frame, so leave-one-step-out (RidgeCV's default) would choose too little of it
        folds = list(GroupKFold(n_splits=min(3, len(set(episode[fit])))).split(episode[fit], groups=episode[fit]))
        for column, (target, unit) in enumerate(TARGETS.items()):
            y = recorded["pose"][:, column]
            for features in ("scene_feature", "F_BEV around the ego"):
                x = recorded[features]
                mean = x[fit].mean(0)
                model = RidgeCV(alphas=np.logspace(-2, 7, 19), cv=folds).fit(x[fit] - mean, y[fit])
                predicted = model.predict(x[test] - mean)
                rmse = float(np.sqrt(np.mean((predicted - y[test]) ** 2)))
                print(f"| {scenario} | {target} | {y[fit | test].std():.3f} {unit} | {features} | "
                      f"{r2_score(y[test], predicted):.2f} | {rmse:.3f} {unit} | {fit.sum()} / {test.sum()} |")

if __name__ == "__main__":
    main()
