"""The collection of python -m rl_veteranad.train.ppo with the faults of its workers handled (docs/operations.md).

``Collection`` is the collector (rl_veteranad/train/ppo_collectors.py ``make_collector``) and its stream of batches: a
worker process that died, a Ray remote collector that no longer answers, or a batch not gathered within
``collector.timeout_s`` (a worker stopped answering; a new collector's first batch with ``actor.compile`` gets
COMPILE_ALLOWANCE_S more) is said on stderr and answered by a new collector, up to ``collector.restarts`` times
in a run; the next fault raises WorkersLost, which the command turns into its exit code 75.
"""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Iterator

from tensordict import TensorDictBase
from tqdm import tqdm

from rl_veteranad.common.pools import how_it_ended, process_state
from rl_veteranad.train.config import PPOConfig
from rl_veteranad.train.ppo_collectors import make_collector, reseed, restart_episodes

PING_S = 30.0  # [s] a Ray remote collector that does not answer a ping within this is taken to be dead
# [s] more for a new collector's first batch with actor.compile: each worker compiles the planning there (measured
# 140 s cold on two cores, more while they are shared; seconds from inductor's disk cache when it holds the graph)
COMPILE_ALLOWANCE_S = 600.0


def dead_workers(collector) -> list[str]:
    """The collector's worker processes that ended, each as "worker i (pid p) ended by SIGKILL" or "... exited
    with code c"; empty for a collector without worker processes, when all live, or once torchrl has closed them
    (its faulty-process check does, after it raised)."""
    out = []
    for i, process in enumerate(getattr(collector, "procs", None) or []):
        try:
            code = process.exitcode
        except ValueError:  # "process object is closed"
            continue
        if code is not None:
            out.append(f"worker {i} (pid {process.pid}) {how_it_ended(code)}")
    return out


def collection_errors(cfg: PPOConfig) -> tuple[type[Exception], ...]:
    """What a collection raises when it lost a worker: torchrl's faulty-process check (a RuntimeError) and, on
    Ray, a remote collector that died (RayActorError)."""
    if cfg.collector.backend == "ray":
        from ray.exceptions import RayActorError  # an optional dependency, there with the ray backend

        return RuntimeError, RayActorError
    return (RuntimeError,)


def dead_remote_collectors(collector) -> list[str]:
    """The Ray remote collectors that no longer answer ("Ray remote collector 1"); empty for a local collector."""
    remote = getattr(collector, "remote_collectors", None)
    if not remote:
        return []
    import ray  # only a RayCollector has remote collectors
    from ray.exceptions import GetTimeoutError, RayActorError

    out = []
    for i, actor in enumerate(remote):
        try:
            ray.get(actor.__ray_call__.remote(lambda self: None), timeout=PING_S)
        except (RayActorError, GetTimeoutError):
            out.append(f"Ray remote collector {i}")
    return out


def lost_worker(error: Exception, collector) -> str | None:
    """The lost worker a collection_errors error stands for, or None for an error that is not about one: torchrl's
    faulty-process check names a local worker; on Ray, the error depends on where the dead collector was met (a
    RayActorError, or gloo's "Connection closed by peer" in the weight sync, both measured), so the remote
    collectors are asked."""
    if isinstance(error, RuntimeError) and "process failed" in str(error):
        return str(error).split(". ")[0]
    dead = dead_remote_collectors(collector)
    return f"{', '.join(dead)} ({str(error).splitlines()[0][:200]})" if dead else None


class CollectionTimeout(Exception):
    """The collector gathered no batch within ``collector.timeout_s``."""


@contextlib.contextmanager
def deadline(seconds: float) -> Iterator[None]:
    """CollectionTimeout in the block once ``seconds`` have passed (SIGALRM: the main thread only).  torchrl's
    gather loop polls its queue every second, so the block is left then; its own bound (MAX_IDLE_COUNT, read
    from the environment when torchrl is imported) is unlimited by default."""
    def expire(signum, frame):
        raise CollectionTimeout
    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def stop_hung_workers(collector) -> list[str]:
    """The collector's live worker processes with what they are doing ("worker 1 (pid p) stopped"), each then
    killed: one of them stopped answering, and torchrl's shutdown would wait for it."""
    out = []
    for i, process in enumerate(getattr(collector, "procs", None) or []):
        if process.is_alive():
            out.append(f"worker {i} (pid {process.pid}) {process_state(process.pid) or 'alive'}")
            process.kill()
            process.join(10)
    return out


class WorkersLost(Exception):
    """A worker died or hung more often than ``collector.restarts`` allow; the message says which and how."""


class Collection:
    """The collector and its stream of batches, with the faults of its workers handled.

    ``policy`` is what the collectors run (ppo_policy.Actors.collector_policy): a new collector is built with its
    weights as they are then.  A worker that died, or a batch not gathered within ``collector.timeout_s`` (a worker
    stopped answering), is said on stderr and answered by a new collector, which collects the iteration again from
    its seeds: with ``collector.reset_every_iteration`` the batch, and so the run, is the one an uninterrupted run
    gets (the episodes in flight are dropped).  After ``collector.restarts`` new collectors in a run, the next
    fault raises WorkersLost.
    """

    def __init__(self, cfg: PPOConfig, policy):
        self.cfg, self.policy, self.restarts = cfg, policy, 0
        self._start()

    def _start(self) -> None:
        self.first_batch = True
        self.collector = make_collector(self.cfg, self.policy)
        self.collector.update_policy_weights_()  # RayCollector sets up its weight sync on the first call
        self.stream = iter(self.collector)

    def next_batch(self, iteration: int):
        """The iteration's batch, its collection seeded by ``reseed`` (a resumed run, or a new collector, repeats)."""
        while True:
            env_seed = reseed(self.cfg.seed, iteration)
            batch, fault = self._collect(iteration, env_seed)
            if fault is None:
                return batch
            self._restart(fault, iteration)

    def _collect(self, iteration: int, env_seed: int) -> tuple[TensorDictBase | None, str | None]:
        """The batch, or what went wrong with the workers."""
        lost = dead_workers(self.collector)  # one that died since the last batch, e.g. during the update
        if lost:
            return None, f"the collector lost {', '.join(lost)}"
        compiling = self.first_batch and self.cfg.actor.compile
        timeout_s = self.cfg.collector.timeout_s + (COMPILE_ALLOWANCE_S if compiling else 0.0)
        try:
            with deadline(timeout_s):
                if self.cfg.collector.reset_every_iteration:
                    restart_episodes(self.collector, env_seed)
                batch = next(self.stream)
                self.first_batch = False
                return batch, None
        except collection_errors(self.cfg) as error:
            lost = lost_worker(error, self.collector)
            if lost is None:
                raise
            return None, f"the collector lost {lost}"
        except CollectionTimeout:
            states = ", ".join(stop_hung_workers(self.collector)) or "no worker process"
            limit = f"collector.timeout_s={self.cfg.collector.timeout_s:g} s" + (
                f" + COMPILE_ALLOWANCE_S={COMPILE_ALLOWANCE_S:g} s (a new collector's first batch with actor.compile)"
                if compiling else "")
            return None, (f"the collector gathered no batch within {limit}, so a worker stopped answering ({states}; "
                          f"all killed)")

    def sync(self, iteration: int) -> None:
        """After an update, once the collection actor holds the new weights (ppo_policy.Actors.sync_collection):
        the collector's own sync of them to its workers; a worker lost on the way gets a new collector, which
        starts with those weights."""
        try:
            self.collector.update_policy_weights_()
        except collection_errors(self.cfg) as error:
            lost = lost_worker(error, self.collector)
            if lost is None:
                raise
            self._restart(f"the collector lost {lost}", iteration,
                          then="a new collector with the updated weights collects the next one")

    def _restart(self, fault: str, iteration: int, then: str = "a new collector collects it again from its seeds"
                 ) -> None:
        if self.restarts == self.cfg.collector.restarts:
            raise WorkersLost(f"{fault} in iteration {iteration + 1}, after {self.restarts} new collectors "
                              f"(collector.restarts={self.cfg.collector.restarts})")
        self.restarts += 1
        tqdm.write(f"{fault} in iteration {iteration + 1}; {then} (restart {self.restarts} of "
                   f"{self.cfg.collector.restarts})", file=sys.stderr)
        stop_hung_workers(self.collector)
        with contextlib.suppress(Exception):  # a broken collector may fail its own shutdown; its workers are gone
            self.collector.shutdown()
        self._start()

    def shutdown(self) -> None:
        self.collector.shutdown()

