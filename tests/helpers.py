"""Helpers that several test files share; the fixtures are in conftest.py.

pytest puts tests/ on sys.path (there is no __init__.py), so a test file imports these with ``from helpers import``.
Everything here is test-only: random weights, hand-made anchors and records, never runs/ or data/.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from envs.metrics import EpisodeRecord
from envs.rollout import EpisodeTask, episode_tasks
from envs.scenarios import resolve_env_configs
from envs.sensors import load_rig
from policies import make_policy
from rl_veteranad.common.checkpoint import save_checkpoint
from rl_veteranad.common.files import REPO_ROOT
from rl_veteranad.common.config import load_yaml
from rl_veteranad.model import VeteranAD

# ------------------------------------------------------------------ a tiny VeteranAD
torch.set_num_threads(1)  # the tiny models' tests time one learner thread, as on the two-core machines
RIG = load_rig("tiny")  # the default camera rig (configs/env/cameras/tiny.yaml), the tiny model's
T, M = 8, 20  # plan steps and modes of the tiny model


def load_benchmark(name: str):
    """The script benchmarks/<name>.py as a module (the benchmarks are scripts, not a package; those that import a
    sibling find it on the path)."""
    folder = Path(__file__).resolve().parents[1] / "benchmarks"  # this checkout's, wherever the package installed from
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))
    spec = importlib.util.spec_from_file_location(name, folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def plausible_anchors(modes: int = M, steps: int = T, seed: int = 0) -> torch.Tensor:
    """TEST ONLY (real anchors are K-means centres of expert plans): constant speed-and-yaw-rate arcs,
    (modes, steps, 3) ego-frame poses at 0.5 s."""
    g = torch.Generator().manual_seed(seed)
    speed = torch.rand(modes, 1, generator=g) * 25.0
    yaw_rate = (torch.rand(modes, 1, generator=g) - 0.5) * 0.4 + 1e-3
    t = torch.arange(1, steps + 1) * 0.5
    heading = yaw_rate * t
    x = speed * torch.sin(heading) / yaw_rate
    y = speed * (1 - torch.cos(heading)) / yaw_rate
    return torch.stack([x, y, heading], dim=-1)


def tiny_config(**planning) -> dict:
    """configs/model/tiny.yaml as a plain mapping, with ``planning`` switches changed."""
    cfg = load_yaml("tiny", "model")
    cfg["planning"].update(planning)
    return cfg


def make_model(seed: int = 0, config: dict | None = None) -> VeteranAD:
    """A tiny VeteranAD with random weights (torch seed ``seed``) and plausible_anchors()."""
    torch.manual_seed(seed)
    return VeteranAD.from_config(config or tiny_config(), plausible_anchors())


def camera_inputs(B: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    """A batch of VeteranAD inputs with the env's shapes and the tiny rig's real calibration: random images,
    a random speed, acceleration and yaw rate, a random one-hot driving command."""
    g = torch.Generator().manual_seed(seed)
    N, _, H, W = RIG.image_shape
    return {
        "images": torch.randint(0, 256, (B, N, 3, H, W), dtype=torch.uint8, generator=g),
        "camera_intrinsics": torch.from_numpy(RIG.intrinsics()).expand(B, -1, -1, -1).clone(),
        "camera_to_ego": torch.from_numpy(RIG.camera_to_ego()).expand(B, -1, -1, -1).clone(),
        "ego_status": torch.cat([torch.rand(B, 1, generator=g) * 25, torch.randn(B, 2, generator=g) * 0.3,
                                 torch.eye(3)[torch.randint(0, 3, (B,), generator=g)]], dim=1),
    }


def save_tiny_checkpoint(path, model: VeteranAD | None = None, **config_changes) -> Path:
    """``model`` (make_model() unless given) saved as a "pretrain" checkpoint (never runs/pretrain/best.pt).

    ``config_changes`` (e.g. encoder={"base_channels": 8}) change the saved config only, not the weights."""
    model = make_model() if model is None else model
    config = model.config
    for key, value in config_changes.items():
        config = {**config, key: {**config[key], **value}}
    save_checkpoint(path, {"kind": "pretrain", "model_config": config, "model_state": model.state_dict(),
                           "anchors": model.anchors})
    return Path(path)


HOLD_DIRECTORY = """
import sys, time
from pathlib import Path
from rl_veteranad.common.files import hold_for_this_process
print(hold_for_this_process(Path(sys.argv[1])), flush=True)
time.sleep(120)
"""


@contextlib.contextmanager
def held_by_another_process(directory: Path) -> Iterator[None]:
    """While inside, a second Python process holds ``directory``'s lock (common.files.hold_for_this_process), as a
    running training run or collection would; it is killed on the way out, which drops the lock."""
    other = subprocess.Popen([sys.executable, "-c", HOLD_DIRECTORY, str(directory)], cwd=REPO_ROOT,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert other.stdout.readline().strip() == "True"
        yield
    finally:
        other.kill()
        other.wait()
        other.stdout.close()


@contextlib.contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """This process's torch threads set to ``threads`` in the block, and put back as they were after it."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# ------------------------------------------------------------------ pictures
def assert_picture(path, size: tuple[int, int] | None = None, coloured: int = 200) -> None:
    """``path`` decodes as a PNG, of ``size`` (width, height) pixels when given, with something drawn in colour:
    at least ``coloured`` pixels whose channels differ by more than 60 (matplotlib's lines, markers and bars; the
    axes, ticks, text and grid of an empty figure are all grey)."""
    from PIL import Image

    with Image.open(path) as image:
        assert image.format == "PNG", f"{path} is a {image.format}, not a PNG"
        assert size is None or image.size == size, f"{path} is {image.size[0]} x {image.size[1]} pixels, not {size}"
        pixels = np.asarray(image.convert("RGB")).astype(int)
    drawn = int((pixels.max(-1) - pixels.min(-1) > 60).sum())
    assert drawn >= coloured, f"{path} has {drawn} coloured pixels: nothing was drawn"


# ------------------------------------------------------------------ stored demonstrations
def all_frames(dataset):
    """Every frame of a rl_veteranad.data dataset as one batch (a TensorDict)."""
    return dataset.get_batch(torch.arange(len(dataset)))


# ------------------------------------------------------------------ short closed-loop episodes on merge
# 3 s episodes (6 plans): constant velocity on merge drives 20 m/s for 3 s, 60 m of the 390 m route
SHORT = {"duration": 3, "compute_labels": False}


def merge_tasks(policy: str, episodes: int = 1, overrides: dict = SHORT) -> list[EpisodeTask]:
    """The first ``episodes`` test-split seeds of merge for ``policy``."""
    return episode_tasks([policy], resolve_env_configs(["merge"], overrides), episodes, "test")


def record(**fields) -> EpisodeRecord:
    """A clean, unfinished 100 m episode unless ``fields`` say otherwise."""
    defaults = dict(policy="p", scenario="merge", seed=0, steps=10, duration=5.0, route_completion=0.5,
                    completed=False, distance=100.0, at_fault_vehicle_collisions=0, static_collisions=0,
                    collisions_not_at_fault=0, off_road=False, timed_out=True, mean_speed=20.0,
                    comfort_violations=0, pdms=1.0, nc=1.0, dac=1.0, ep=1.0, ttc=1.0, comfort=1.0,
                    planning_latency_ms=1.0, failure=None)
    return EpisodeRecord(**(defaults | fields))


class RaisesAtStepTwo:
    """A policy that drives constant velocity for two plans, then raises."""

    def reset(self, env) -> None:
        self.step = 0

    def act(self, observation, env):
        self.step += 1
        if self.step > 2:
            raise RuntimeError("planner blew up")
        return make_policy("constant-velocity").act(observation, env)


class SigtermInSecondEpisode:
    """Constant velocity, which sends this process SIGTERM as its second episode starts (a scheduler's stop)."""

    episodes = 0

    def reset(self, env) -> None:
        SigtermInSecondEpisode.episodes += 1
        if SigtermInSecondEpisode.episodes == 2:
            signal.raise_signal(signal.SIGTERM)

    def act(self, observation, env):
        return make_policy("constant-velocity").act(observation, env)


class NanPlan:
    """A policy whose every plan is NaN."""

    def reset(self, env) -> None:
        pass

    def act(self, observation, env):
        return np.full((8, 3), np.nan, dtype=np.float32)


# ------------------------------------------------------------------ fault injection in worker processes
KILL_MARK = "VETERANAD_TEST_KILL_MARK"  # a file path: the first worker to reach the fault creates it and dies
FAULT_SIGNAL = "VETERANAD_TEST_FAULT_SIGNAL"  # the fault's signal: SIGKILL unless set (SIGSTOP: a hang, alive)
FAULT_TARGET = "VETERANAD_TEST_FAULT_TARGET"  # a pid (the main process's): the worker signals it, not itself


def _fault() -> None:
    Path(os.environ[KILL_MARK]).write_text("faulted")
    pid = int(os.environ.get(FAULT_TARGET, os.getpid()))
    os.kill(pid, signal.Signals[os.environ.get(FAULT_SIGNAL, "SIGKILL")])


def square_or_fault(i: int) -> int:
    """A pool task: i * i, but the worker running task 3 faults (``_fault``) the first time, or every time when
    the mark's path ends in "always"."""
    mark = Path(os.environ[KILL_MARK])
    if i == 3 and (mark.name.endswith("always") or not mark.exists()):
        _fault()
    return i * i


class FaultsOnce:
    """Constant velocity, whose worker process faults (``_fault``) at its first plan the first time."""

    def __init__(self):
        self.policy = make_policy("constant-velocity")

    def reset(self, env) -> None:
        self.policy.reset(env)

    def act(self, observation, env):
        if not Path(os.environ[KILL_MARK]).exists():
            _fault()
        return self.policy.act(observation, env)


def build_faults_once(spec: str):
    """build_policy for envs.rollout.run_episodes: every policy is FaultsOnce."""
    return FaultsOnce()
