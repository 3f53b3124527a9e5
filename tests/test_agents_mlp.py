"""AgentsMLP (rl_veteranad/model/agents_mlp.py), the PPO-from-scratch baseline on the privileged agents table: its outputs,
its blindness to padded rows, a tiny PPO run with cameras off, evaluation in an env with cameras, resume, and the
planner recorded in (and read from) checkpoints.  Test-only anchors and random weights throughout."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import M, T, plausible_anchors
from tensordict import TensorDict

import envs  # noqa: F401  (registers the veteranad/* scenarios)
from envs.scenarios import env_id
from rl_veteranad.model.agents_mlp import AgentsMLP
from policies.checkpoint_policy import CheckpointPolicy, ObservationMismatchError
from rl_veteranad.model.planners import build_planner, model_from_checkpoint
from policies.veteranad_actor.actor import make_actor
from policies.veteranad_actor.keys import LOG_PROB_KEY, PACKED_KEY
from rl_veteranad.train import ppo
from rl_veteranad.common.checkpoint import load_checkpoint
from rl_veteranad.common.config import ConfigError
from rl_veteranad.model import VeteranAD

Q = 16


def make_mlp(seed: int = 0) -> AgentsMLP:
    torch.manual_seed(seed)
    return build_planner("agents_mlp", plausible_anchors())


def make_batch(B: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    agents = torch.randn(B, Q, 8, generator=g) * torch.tensor([20.0, 5.0, 1.0, 1.0, 1.0, 5.0, 1.0, 1.0])
    agents[..., 7] = (torch.arange(Q) < 5).float()  # 5 real agents, 11 padded rows
    return {"agents": agents, "ego_status": torch.tensor([[8.0, 0.5, 0.01, 0.0, 1.0, 0.0]]).expand(B, 6).clone()}


# ------------------------------------------------------------------ the model
def test_outputs_have_the_actor_contract_and_the_trajectories_are_the_anchors():
    model = make_mlp()
    out = model(make_batch())
    assert {k: tuple(v.shape) for k, v in out.items()} == {
        "trajectories": (3, M, T, 3), "scores": (3, M), "features": (3, M, 64), "scene_feature": (3, 64)}
    assert all(torch.isfinite(v).all() for v in out.values())
    assert torch.equal(out["trajectories"], model.anchors.expand(3, -1, -1, -1))
    assert model.config["planner"] == "agents_mlp"
    # its plain-dict config and state rebuild the same model (what a checkpoint stores)
    rebuilt = AgentsMLP.from_config(model.config, model.anchors)
    rebuilt.load_state_dict(model.state_dict())
    for key, value in rebuilt(make_batch()).items():
        assert torch.equal(value, out[key]), key


def test_padded_rows_do_not_change_the_output_and_real_rows_do():
    model = make_mlp()
    batch = make_batch()
    with torch.no_grad():
        reference = model(batch)
        junk = {**batch, "agents": batch["agents"].clone()}
        junk["agents"][:, 5:, :7] = torch.randn(3, Q - 5, 7) * 100
        junk["agents"][0, 9, :3] = float("nan")
        for key, value in model(junk).items():
            assert torch.equal(value, reference[key]), key
        shuffled = {**batch, "agents": batch["agents"][:, torch.randperm(Q)]}
        torch.testing.assert_close(model(shuffled)["scores"], reference["scores"])
        moved = {**batch, "agents": batch["agents"].clone()}
        moved["agents"][:, 0, 0] += 10.0
        assert not torch.allclose(model(moved)["scene_feature"], reference["scene_feature"])
        empty = {**batch, "agents": torch.zeros(3, Q, 8)}
        assert all(torch.isfinite(v).all() for v in model(empty).values())


def test_gradients_reach_every_mlp_through_the_actor():
    model = make_mlp()
    actor = make_actor(model)
    td = TensorDict(make_batch(), batch_size=[3])
    with torch.no_grad():
        sampled = actor(td.clone())
    dist = actor.get_dist(td.clone())
    dist.log_prob(sampled[PACKED_KEY]).sum().backward()
    for name in ("agent_encoder", "scene_encoder", "mode_encoder", "score"):
        grads = [p.grad for p in getattr(model, name).parameters()]
        assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0, name
    assert actor.in_keys == ["agents", "ego_status"] and LOG_PROB_KEY in sampled


def test_config_refusals():
    base = make_mlp().config
    with pytest.raises(ConfigError, match=r"unknown config key 'model.width'"):
        build_planner({**base, "width": 3}, plausible_anchors())
    with pytest.raises(ConfigError, match="unknown planner 'mlp'"):
        build_planner({**base, "planner": "mlp"}, plausible_anchors())
    with pytest.raises(ValueError, match="anchors have shape"):
        build_planner({**base, "modes": 4}, plausible_anchors())


# ------------------------------------------------------------------ PPO, evaluation, checkpoints
TINY = ["--init", "scratch", "model=agents_mlp", "regularization.kind=none", "iterations=2",
        "collector.frames_per_batch=16", "collector.workers=1", "optim.minibatch_size=8", "optim.epochs=1",
        "optim.critic_warmup_iterations=0", "scenarios=[merge]", "eval.every=2", "eval.episodes=1", "eval.workers=1",
        "env={duration: 3}", "env.cameras=null", "threads=1"]


@pytest.fixture(scope="module")
def mlp_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("mlp")
    torch.save({"anchors": plausible_anchors()}, root / "anchors.pt")
    seen = []  # the keys of every collected batch
    original = ppo.batch_statistics

    def spy(batch):
        seen.append(set(batch.keys()))
        return original(batch)

    ppo.batch_statistics = spy
    try:
        assert ppo.main([*TINY, f"anchors={root / 'anchors.pt'}", f"run_dir={root / 'run'}"]) == 0
    finally:
        ppo.batch_statistics = original
    return root, seen


def test_ppo_from_scratch_with_cameras_off_trains_the_mlp_on_agents(mlp_run):
    root, seen = mlp_run
    assert len(seen) == 2 and all({"agents", "ego_status"} <= keys and "images" not in keys for keys in seen)
    last = load_checkpoint(root / "run" / "last.pt", kind="ppo")
    assert last["planner"] == "agents_mlp" and last["model_config"]["planner"] == "agents_mlp"
    assert last["iteration"] == 2 and last["frames"] == 32
    assert torch.equal(last["anchors"], plausible_anchors())  # the collector never wrote into the anchors
    start = last["reference"]["model_state"]
    assert any(not torch.equal(last["model_state"][k], start[k]) for k in start if k.startswith("agent_encoder."))
    assert isinstance(model_from_checkpoint(root / "run" / "last.pt", kind="ppo"), AgentsMLP)


def test_checkpoint_drives_an_env_with_cameras_and_refuses_one_without_agents(mlp_run):
    root, _ = mlp_run
    policy = CheckpointPolicy(root / "run" / "best.pt")
    assert isinstance(policy.model, AgentsMLP)
    env = gym.make(env_id("merge"), config={"duration": 3})  # the default rig: images are rendered, and ignored
    observation, _ = env.reset(seed=0)
    assert "images" in observation
    policy.reset(env.unwrapped)
    plan = policy.act(observation, env.unwrapped)
    assert plan.shape == (8, 3) and plan.dtype == np.float32 and np.isfinite(plan).all()
    assert policy.last_modes is not None and policy.last_perception is None  # it reads the true agents
    env.step(plan)
    env.close()
    with pytest.raises(ObservationMismatchError, match=r"agents_mlp planner\) reads agents \(16, 8\).* lacks "
                                                       r"\['agents'\]"):
        policy.check_observation_space(gym.spaces.Dict({"ego_status": env.observation_space["ego_status"]}))


def test_resume_continues_the_mlp_run(mlp_run, tmp_path):
    root, _ = mlp_run
    import shutil

    shutil.copytree(root / "run", tmp_path / "run")
    args = [a for a in TINY if a not in ("--init", "scratch") and not a.startswith("iterations=")]
    assert ppo.main(["--resume", *args, "iterations=3", f"anchors={root / 'anchors.pt'}",
                     f"run_dir={tmp_path / 'run'}"]) == 0
    last = load_checkpoint(tmp_path / "run" / "last.pt", kind="ppo")
    assert (last["iteration"], last["frames"], last["planner"]) == (3, 48, "agents_mlp")


def test_a_planner_mismatch_is_refused_and_old_veteranad_checkpoints_still_load(mlp_run, tiny_checkpoint, tmp_path,
                                                                                capsys):
    root, _ = mlp_run
    assert ppo.main(["--init", str(root / "run" / "last.pt"), "model=tiny", "regularization.kind=none",
                     f"run_dir={tmp_path / 'refused'}"]) == 2
    assert "holds a 'agents_mlp' planner, but the run's model config builds 'veteranad'" in capsys.readouterr().err
    old = tiny_checkpoint  # a VeteranAD checkpoint as they were written before checkpoints named their planner
    assert "planner" not in load_checkpoint(old)
    assert isinstance(CheckpointPolicy(old).model, VeteranAD)
    assert isinstance(model_from_checkpoint(old), VeteranAD)
