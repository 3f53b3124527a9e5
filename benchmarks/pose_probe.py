"""Does the frozen perception see where the ego is on its road, and do the plans correct it?  A linear probe of
the planner's features, and of its plans' response to the pose.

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
of the features does not find it.  The same fit is made to the lateral correction the driven plan needs (the
expert plan's y minus the driven plan's, at 1, 2 and 4 s): what a refinement of the driven mode
(``guidance.refined_mode: driven``) would have to read.

The second table asks whether the plans correct the pose.  At every step it also records PDM-Closed's plan from
the state (the expert the guidance imitates), the driven plan, and the mode nearest the expert plan, bare (P_f)
and with the checkpoint's own mean refinement (what expert guidance trains, policies.oracles' oracle-choice).
For each, a least-squares fit of the plan's lateral position y [m] at 1, 2 and 4 s on the lateral offset and the
heading error gives its gains: how far the plan moves across per metre of offset and per radian of heading error.
The expert's gains are the correction closed loop needs; a refinement that learned it moves the nearest mode's
gains from P_f's toward the expert's.  Beside them, the mean |y - the expert's y| at each horizon, and the same
for the anchor nearest the expert plan (a vocabulary of M fixed plans with a perfect scorer): what the planning's
offsets add over its anchors is the gap between that row and the nearest mode's.

The last table is the offline yardstick of ``actor.refinement_bev``: the actor's own window embedding (EgoBEV,
width 64) and an MLP, fitted by Adam (lr 1e-3, minibatches of 128, L1) to the lateral correction the driven plan
needs at every waypoint on the fitted episodes, scored by held-out R^2 after 160 steps (one iteration of the PPO
loop's 16 minibatch steps x 10) and after WINDOW_FIT_STEPS.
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
from sklearn.metrics import r2_score
from sklearn.model_selection import GroupKFold
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.frames import wrap_angle  # noqa: E402
from envs.rollout import EpisodeRunner, EpisodeTask  # noqa: E402
from envs.scenarios import SCENARIOS, resolve_env_configs, scenario_seeds  # noqa: E402
from policies.checkpoint_policy import CheckpointPolicy  # noqa: E402
from policies.experts import PDMClosedPolicy  # noqa: E402
from policies.veteranad_actor.actor import EgoBEV, ego_window, observation_keys, run_planner  # noqa: E402
from policies.veteranad_actor.config import ActorConfig  # noqa: E402
from policies.veteranad_actor.distribution import nearest_modes  # noqa: E402
from rl_veteranad.model.heads import MLP  # noqa: E402

# what is probed (pose_errors' order): name -> its unit
TARGETS = {"lateral offset": "m", "heading error": "rad", "route heading 20 m ahead": "rad"}
# the recorded plans (T, 3): name -> what it is; and the waypoints whose lateral position is fitted
PLANS = {"expert plan": "PDM-Closed's plan from the state", "driven plan": "the checkpoint's (argmax, refined)",
         "nearest anchor": "the anchor nearest the expert plan, what the planning starts that mode from",
         "nearest mode P_f": "the mode nearest the expert plan, bare",
         "nearest mode refined": "that mode with the checkpoint's mean refinement"}
HORIZON_WAYPOINTS = {"1 s": 1, "2 s": 3, "4 s": 7}  # at policy_frequency 2 Hz, waypoint i is at 0.5 (i + 1) s
WINDOW = ActorConfig().refinement_window  # [m] the F_BEV cells recorded: actor.refinement_window's default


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
    """The checkpoint's deterministic policy, also keeping each step's features (with each mode's Q_traj and P_f and
    the driven mode), the simulator's pose errors and the plans of PLANS."""

    def __init__(self, path: str):
        super().__init__(path)
        self.bev_window = ego_window(self.model.cfg.bev, WINDOW)
        self.expert = PDMClosedPolicy()
        self.rows: list[dict[str, np.ndarray]] = []

    def reset(self, env) -> None:
        super().reset(env)
        self.expert.reset(env)

    @torch.no_grad()
    def act(self, observation: dict, env=None) -> np.ndarray:
        out = run_planner(self.model, *(torch.as_tensor(np.asarray(observation[k]))[None]
                                        for k in observation_keys(self.model)), with_scene=True)
        expert_plan = self.expert.act(observation, env)
        driven = super().act(observation, env)
        modes = self.last_modes
        nearest = int(nearest_modes(torch.from_numpy(modes.plans), torch.from_numpy(expert_plan)))
        anchor = self.model.anchors[nearest_modes(self.model.anchors, torch.from_numpy(expert_plan))].numpy()
        plans = dict(zip(PLANS, (expert_plan, driven, anchor, modes.plans[nearest], modes.refined[nearest])))
        self.rows.append({"scene_feature": out["scene_feature"][0].numpy(),
                          "F_BEV around the ego": out["F_BEV"][0][:, self.bev_window[0], self.bev_window[1]]
                          .flatten().numpy(),
                          # each mode's Q_traj and P_f and the driven one, for benchmarks/refinement_yardstick.py
                          "Q_traj": out["features"][0].numpy(), "P_f": out["trajectories"][0].numpy(),
                          "chosen": np.array(modes.chosen), "pose": pose_errors(env), **plans})
        return driven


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
        missing = sorted({"index", "episode", "pose", *PLANS} - set(stored))
        if missing:
            parser.error(f"--steps {args.steps} lacks {missing} (recorded by an older pose_probe.py): delete it, "
                         "and the drive records it again")
        index, episode = stored.pop("index"), stored.pop("episode")
        recorded = stored
    else:
        recorded, index, episode = drive(args.checkpoint, args.scenarios, args.episodes)
        if args.steps is not None:
            np.savez(args.steps, index=index, episode=episode, **recorded)
    held_out = index >= min(max(round(0.75 * args.episodes), 1), args.episodes - 1)
    print(f"{args.checkpoint}: {len(episode)} steps of {args.episodes} val episodes per scenario; each scenario "
          f"fitted on its first {args.episodes - len(set(index[held_out]))} seeds' episodes, scored on the rest")
    print("\n| scenario | target | its std | feature set | held-out R^2 | held-out RMSE | steps fitted / held out |"
          "\n|---|---|---:|---|---:|---:|---:|")
    for number, scenario in enumerate(args.scenarios):
        fit = (episode // args.episodes == number) & ~held_out
        test = (episode // args.episodes == number) & held_out
        # the ridge's strength by cross-validation over whole episodes: a step's neighbours are nearly the same
        # frame, so leave-one-step-out (RidgeCV's default) would choose too little of it
        folds = list(GroupKFold(n_splits=min(3, len(set(episode[fit])))).split(episode[fit], groups=episode[fit]))
        for target, (y, unit) in probe_targets(recorded).items():
            for features in ("scene_feature", "F_BEV around the ego"):
                x = recorded[features]
                mean = x[fit].mean(0)
                model = RidgeCV(alphas=np.logspace(-2, 7, 19), cv=folds).fit(x[fit] - mean, y[fit])
                predicted = model.predict(x[test] - mean)
                rmse = float(np.sqrt(np.mean((predicted - y[test]) ** 2)))
                print(f"| {scenario} | {target} | {y[fit | test].std():.3f} {unit} | {features} | "
                      f"{r2_score(y[test], predicted):.2f} | {rmse:.3f} {unit} | {fit.sum()} / {test.sum()} |")
    print_plan_response(recorded, episode // args.episodes, args.scenarios)
    print_window_network_fit(recorded, episode // args.episodes, held_out, args.scenarios,
                             CheckpointPolicy(args.checkpoint).model.cfg)


def probe_targets(recorded: dict[str, np.ndarray]) -> dict[str, tuple[np.ndarray, str]]:
    """What the ridge is fitted to, each with its unit: the pose errors (TARGETS), and the lateral correction the
    driven plan needs (the expert's y minus the driven plan's) at each HORIZON_WAYPOINTS horizon, what a
    refinement of the driven mode would have to read from the features."""
    targets = {name: (recorded["pose"][:, column], unit) for column, (name, unit) in enumerate(TARGETS.items())}
    for horizon, waypoint in HORIZON_WAYPOINTS.items():
        correction = recorded["expert plan"][:, waypoint, 1] - recorded["driven plan"][:, waypoint, 1]
        targets[f"expert y - driven y at {horizon}"] = (correction, "m")
    return targets


WINDOW_FIT_STEPS = 2000


def print_window_network_fit(recorded: dict[str, np.ndarray], scenario_of: np.ndarray, held_out: np.ndarray,
                             scenarios: list[str], model_cfg) -> None:
    """The table of the window network's held-out R^2 on the driven plan's lateral correction (the docstring)."""
    torch.manual_seed(0)
    window = torch.as_tensor(recorded["F_BEV around the ego"]).float()
    correction = torch.as_tensor(recorded["expert plan"][..., 1] - recorded["driven plan"][..., 1]).float()
    network = nn.Sequential(EgoBEV(model_cfg, 64, WINDOW).embed, MLP(64, 64, correction.shape[-1], activation=nn.GELU))
    optimizer = torch.optim.Adam(network.parameters(), lr=1e-3)
    fit = np.flatnonzero(~held_out)
    scores = {}
    for step in range(1, WINDOW_FIT_STEPS + 1):
        rows = torch.as_tensor(np.random.default_rng(step).choice(fit, 128))
        loss = (network(window[rows]) - correction[rows]).abs().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step in (160, WINDOW_FIT_STEPS):
            with torch.no_grad():
                scores[step] = network(window).numpy()
    print(f"\n| scenario | horizon | held-out R^2 of the window network after 160 / {WINDOW_FIT_STEPS} steps |"
          "\n|---|---|---:|")
    for number, scenario in enumerate(scenarios):
        test = (scenario_of == number) & held_out
        for horizon, waypoint in HORIZON_WAYPOINTS.items():
            r2 = [r2_score(correction[test, waypoint].numpy(), scores[step][test, waypoint]) for step in sorted(scores)]
            print(f"| {scenario} | {horizon} | {r2[0]:.2f} / {r2[1]:.2f} |")


def print_plan_response(recorded: dict[str, np.ndarray], scenario_of: np.ndarray, scenarios: list[str]) -> None:
    """The table of the plans' lateral gains on the pose errors (the module's docstring), over all steps."""
    print("\n| scenario | plan | horizon | y per m of lateral offset | y per rad of heading error | "
          "mean abs y - expert's [m] |\n|---|---|---|---:|---:|---:|")
    for number, scenario in enumerate(scenarios):
        steps = scenario_of == number
        pose = recorded["pose"][steps][:, :2]
        design = np.column_stack([pose, np.ones(len(pose))])
        for plan in PLANS:
            for horizon, waypoint in HORIZON_WAYPOINTS.items():
                lateral = recorded[plan][steps][:, waypoint, 1]
                (offset_gain, heading_gain, _), *_ = np.linalg.lstsq(design, lateral, rcond=None)
                gap = np.abs(lateral - recorded["expert plan"][steps][:, waypoint, 1]).mean()
                print(f"| {scenario} | {plan} | {horizon} | {offset_gain:+.2f} | {heading_gain:+.1f} | {gap:.2f} |")

if __name__ == "__main__":
    main()
