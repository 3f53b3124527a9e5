"""K-means anchored trajectories: the M modes that initialize VeteranAD's trajectory queries.

Clustering runs on the (x, y) waypoints only (8 x 2 = 16 numbers per plan, in
metres), and each anchor's heading at each step is the circular mean of its
members' headings.  Why not cluster on (x, y, heading) flattened: heading is in
radians, positions in metres, so any weight given to it is arbitrary (unscaled
it barely matters, scaled up it splits clusters by a few degrees that the
waypoints already imply: heading is close to the path's tangent); clustering
on positions is what the anchor-based planners do (VADv2, Hydra-MDP,
DiffusionDrive's K-means over waypoints), and the circular mean (not the
arithmetic one) is right for angles near +-pi.

Anchors are sorted by their final pose (lateral y, then forward x) so that
their order does not depend on K-means' label numbering.

File ``<data_dir>/anchors.pt`` (``torch.save`` of plain types, read with
``torch.load(weights_only=True)``)::

    {"format_version": 1, "anchors": float32 (M, 8, 3) ego frame (x fwd, y left, heading ccw),
     "num_anchors": M, "seed": int, "n_init": int, "num_plans": int, "clustering": "xy+circular-mean-heading",
     "env_config_hash": str (the dataset's), "inertia": float}
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from envs.tracker import PLAN_STEPS
from rl_veteranad.common.files import replacing
from rl_veteranad.data.dataset import load_dataset
from rl_veteranad.model.veteranad import ModelInputError, check_anchors

FORMAT_VERSION = 1
ANCHORS_FILE = "anchors.pt"
CLUSTERING = "xy+circular-mean-heading"
FIX = "fit them again (python -m rl_veteranad.train.pretrain fits them after collecting the demonstrations)"


class AnchorsError(ValueError):
    """Missing, corrupt or mismatched anchors; the message names the problem and the fix."""


def fit_anchors(plans, num_anchors: int = 20, seed: int = 0, n_init: int = 10) -> tuple[torch.Tensor, float]:
    """K-means anchors (M, 8, 3) float32 of ``plans`` (N, 8, 3) and the clustering's inertia [m^2].

    The same plans and seed give identical anchors.
    """
    from sklearn.cluster import KMeans

    plans = np.asarray(plans.detach().cpu() if torch.is_tensor(plans) else plans, dtype=np.float64)
    if plans.ndim != 3 or plans.shape[1:] != (PLAN_STEPS, 3):
        raise ValueError(f"plans must have shape (N, {PLAN_STEPS}, 3), got {plans.shape}")
    if not np.all(np.isfinite(plans)):
        raise ValueError("plans contain non-finite values")
    xy = plans[:, :, :2].reshape(len(plans), -1)
    distinct = len(np.unique(xy, axis=0))
    if distinct < num_anchors:
        raise ValueError(f"{num_anchors} anchors need at least {num_anchors} distinct plans, got {distinct} "
                         f"(of {len(plans)}): collect more demonstrations or lower anchors.num_anchors")
    kmeans = KMeans(n_clusters=num_anchors, random_state=seed, n_init=n_init).fit(xy)
    labels = kmeans.labels_
    anchors = np.zeros((num_anchors, PLAN_STEPS, 3))
    for k in range(num_anchors):
        members = plans[labels == k]
        anchors[k, :, :2] = kmeans.cluster_centers_[k].reshape(PLAN_STEPS, 2)
        anchors[k, :, 2] = np.arctan2(np.sin(members[:, :, 2]).mean(0), np.cos(members[:, :, 2]).mean(0))
    order = np.lexsort((anchors[:, -1, 0], anchors[:, -1, 1]))
    return torch.from_numpy(anchors[order].astype(np.float32)), float(kmeans.inertia_)


def anchors_path(data_dir: str | Path) -> Path:
    return Path(data_dir) / ANCHORS_FILE


def save_anchors(path: str | Path, anchors: torch.Tensor, *, seed: int, n_init: int, num_plans: int,
                 env_config_hash: str, inertia: float = float("nan")) -> dict:
    """Write the anchors file atomically (temporary file, then rename); returns what was saved."""
    anchors = torch.as_tensor(anchors, dtype=torch.float32).detach().cpu().contiguous()
    check_anchors(anchors, None, PLAN_STEPS, "")
    record = {
        "format_version": FORMAT_VERSION,
        "anchors": anchors,
        "num_anchors": int(anchors.shape[0]),
        "seed": int(seed),
        "n_init": int(n_init),
        "num_plans": int(num_plans),
        "clustering": CLUSTERING,
        "env_config_hash": str(env_config_hash),
        "inertia": float(inertia),
    }
    with replacing(path) as temporary:
        torch.save(record, temporary)
    return record


def _check_loaded(anchors: Any, path: Path) -> None:
    try:
        check_anchors(anchors, None, PLAN_STEPS, f": delete it and {FIX}")
    except ModelInputError as error:
        raise AnchorsError(f"anchors file {path}: {error}") from error


def _read(path: str | Path) -> tuple[Path, Any]:
    """The file (``anchors.pt`` for a dataset directory) and what it holds; AnchorsError if missing or unreadable."""
    path = Path(path)
    if path.is_dir():
        path = anchors_path(path)
    if not path.exists():
        raise AnchorsError(f"no anchors at {path}: {FIX}")
    try:
        return path, torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # unpickling errors of every kind: truncated, not a torch file, foreign objects
        raise AnchorsError(f"anchors file {path} is corrupt or not an anchors file "
                           f"({type(error).__name__}: {error}): delete it and {FIX}") from error


def load_anchors(path: str | Path, num_anchors: int | None = None, env_config_hash: str | None = None) -> dict:
    """The saved anchors record (see the module docstring), checked; AnchorsError if missing, corrupt or mismatched."""
    path, record = _read(path)
    if not isinstance(record, dict) or "anchors" not in record:
        raise AnchorsError(f"anchors file {path} is not an anchors file (no 'anchors' entry): delete it and {FIX}")
    if record.get("format_version") != FORMAT_VERSION:
        raise AnchorsError(f"anchors file {path} has format version {record.get('format_version')}, this code "
                           f"reads {FORMAT_VERSION}: {FIX}")
    anchors = record["anchors"]
    _check_loaded(anchors, path)
    if anchors.dtype != torch.float32:
        raise AnchorsError(f"anchors in {path} must be float32, got {anchors.dtype}: delete it and {FIX}")
    if record.get("num_anchors") != anchors.shape[0]:
        raise AnchorsError(f"anchors file {path} says num_anchors={record.get('num_anchors')} but holds "
                           f"{anchors.shape[0]}: delete it and {FIX}")
    if num_anchors is not None and anchors.shape[0] != num_anchors:
        raise AnchorsError(f"anchors file {path} holds {anchors.shape[0]} anchors, {num_anchors} were asked for "
                           f"(anchors.num_anchors): {FIX}")
    if env_config_hash is not None and record.get("env_config_hash") != env_config_hash:
        raise AnchorsError(f"anchors file {path} was fitted on a dataset with env config hash "
                           f"{record.get('env_config_hash')}, this dataset has {env_config_hash}: {FIX}")
    return record


def read_anchors(path: str | Path) -> torch.Tensor:
    """The (M, 8, 3) anchors a file holds, as float32: an anchors record, a checkpoint (its planner's anchors) or
    a bare tensor; AnchorsError if it is missing, unreadable or holds no such anchors."""
    path, data = _read(path)
    if isinstance(data, dict):
        if "anchors" not in data:
            raise AnchorsError(f"{path} has no 'anchors' entry: pass an anchors file ({FIX}), a checkpoint or an "
                               f"(M, {PLAN_STEPS}, 3) tensor")
        data = data["anchors"]
    _check_loaded(data, path)
    return data.float()


def plot_anchors(anchors: torch.Tensor, run_dir: str | Path, plans=None, filename: str = "anchors.png",
                 max_plans: int = 400, seed: int = 0) -> Path:
    """PNG of the anchors in the ego frame (x forward up, y left to the left), over a sample of ``plans``."""
    import matplotlib
    from matplotlib.figure import Figure  # no pyplot: no global backend or figure state

    anchors = np.asarray(torch.as_tensor(anchors).detach().cpu())
    figure = Figure(figsize=(5, 7), dpi=110)
    ax = figure.add_subplot()
    if plans is not None:
        plans = np.asarray(torch.as_tensor(plans).detach().cpu())
        rng = np.random.default_rng(seed)
        sample = plans[rng.choice(len(plans), min(max_plans, len(plans)), replace=False)]
        for plan in sample:
            ax.plot(plan[:, 1], plan[:, 0], color="0.8", lw=0.5, zorder=1)
    cmap = matplotlib.colormaps["tab20"]
    for k, anchor in enumerate(anchors):
        xy = np.concatenate([[[0.0, 0.0]], anchor[:, :2]])
        ax.plot(xy[:, 1], xy[:, 0], "-o", ms=2.5, lw=1.5, color=cmap(k % 20), zorder=2)
    ax.plot([0], [0], marker="^", color="k", ms=9, zorder=3)
    ax.invert_xaxis()  # y is to the left
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("y [m] (left)")
    ax.set_ylabel("x [m] (forward)")
    ax.set_title(f"{len(anchors)} K-means anchors (4 s)" + ("" if plans is None else f" over {len(plans)} plans"))
    ax.grid(alpha=0.3)
    out = Path(run_dir) / filename
    with replacing(out) as temporary:
        figure.savefig(temporary, bbox_inches="tight")
    return out


def build_anchors(data_dir: str | Path, anchors_config: dict, run_dir: str | Path | None = None,
                  reuse: bool = True) -> dict:
    """Anchors of the train split at ``data_dir`` as ``anchors_config`` (configs/pretrain.yaml) says, saved
    beside the dataset (reused if it was fitted with the same settings on the same frames), plotted to
    ``run_dir``."""
    dataset = load_dataset(data_dir, "train")
    plans = dataset.column("future_plan")
    m, seed, n_init = (int(anchors_config[k]) for k in ("num_anchors", "seed", "n_init"))
    path = anchors_path(data_dir)
    record = None
    if reuse and path.exists():
        try:
            old = load_anchors(path, m, dataset.env_config_hash)
            if (old["seed"], old["n_init"], old["num_plans"]) == (seed, n_init, len(plans)):
                record = old
        except AnchorsError:
            pass
    if record is None:
        anchors, inertia = fit_anchors(plans, m, seed, n_init)
        record = save_anchors(path, anchors, seed=seed, n_init=n_init, num_plans=len(plans),
                              env_config_hash=dataset.env_config_hash, inertia=inertia)
    if run_dir is not None:
        plot_anchors(record["anchors"], run_dir, plans)
    return record
