"""Reading: the complete shards of a split as one zero-copy, indexable dataset."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from envs.scenarios import SCENARIOS
from rl_veteranad.data.identity import check_env_configs
from rl_veteranad.data.layout import SHARDS, DatasetError
from rl_veteranad.data.manifest import read_manifest
from rl_veteranad.data.shards import verify_shard


class DemonstrationDataset(torch.utils.data.Dataset):
    """The complete shards of one split as one indexable dataset, without copying them into memory.

    Frames are ordered by scenario (``SCENARIOS`` order), then seed, then step, whatever order the shards
    were collected in.
    """

    def __init__(self, data_dir: str | Path, split: str, manifest: dict, names: list[str], shards: list[TensorDict]):
        self.data_dir = Path(data_dir)
        self.split = split
        self.manifest = manifest
        self.shard_names = names
        self.shards = shards
        lengths = torch.tensor([int(td.batch_size[0]) for td in shards], dtype=torch.long)
        self._ends = torch.cumsum(lengths, 0)
        self._starts = self._ends - lengths

    @property
    def env_config_hash(self) -> str:
        return self.manifest["env_config_hash"]

    @property
    def rig_config_hash(self) -> str:
        return self.manifest["rig_config_hash"]

    @property
    def scenarios(self) -> list[str]:
        return sorted({self.manifest["shards"][n]["scenario"] for n in self.shard_names}, key=SCENARIOS.index)

    def keys(self) -> list[str]:
        return sorted(self.shards[0].keys()) if self.shards else []

    def __len__(self) -> int:
        return int(self._ends[-1]) if len(self.shards) else 0

    def _locate(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = len(self)
        index = torch.where(index < 0, index + n, index)
        if index.numel() and (int(index.min()) < 0 or int(index.max()) >= n):
            raise IndexError(f"frame index out of range for a dataset of {n} frames")
        shard = torch.searchsorted(self._ends, index, right=True)
        return shard, index - self._starts[shard]

    def __getitem__(self, index: int) -> TensorDict:
        if isinstance(index, slice):
            return self.get_batch(range(len(self))[index])
        if not isinstance(index, (int, np.integer)) and not (torch.is_tensor(index) and index.ndim == 0):
            return self.get_batch(index)
        shard, local = self._locate(torch.tensor([int(index)]))
        return self.shards[int(shard)][int(local)]

    def get_batch(self, indices) -> TensorDict:
        """Frames at ``indices`` (any order, repeats allowed) as one TensorDict of batch size len(indices)."""
        index = torch.as_tensor(list(indices) if isinstance(indices, range) else indices, dtype=torch.long).reshape(-1)
        shard, local = self._locate(index)
        pieces, positions = [], []
        for s in torch.unique(shard).tolist():
            mask = shard == s
            pieces.append(self.shards[s][local[mask]])
            positions.append(torch.nonzero(mask).reshape(-1))
        if not pieces:
            return self.shards[0][:0].clone() if self.shards else TensorDict({}, batch_size=[0])
        batch = torch.cat(pieces) if len(pieces) > 1 else pieces[0]
        if len(pieces) == 1:
            return batch
        return batch[torch.argsort(torch.cat(positions))]

    def __getitems__(self, indices: list[int]) -> TensorDict:  # torch DataLoader's batched fetch
        return self.get_batch(indices)

    def column(self, key: str) -> torch.Tensor:
        """One field over the whole split, e.g. ``future_plan`` (N, 8, 3) for the anchors (a copy)."""
        if not self.shards:
            raise DatasetError(f"the '{self.split}' split at {self.data_dir} holds no frames")
        return torch.cat([td[key].as_subclass(torch.Tensor) for td in self.shards])


def load_dataset(data_dir: str | Path, split: str = "train", scenarios: Sequence[str] | None = None,
                 env_configs: dict[str, dict] | None = None, checksums: bool = False) -> DemonstrationDataset:
    """The complete shards of ``split`` (optionally only some scenarios), each verified before it is opened.

    ``env_configs`` (scenario -> resolved env config): refuse a dataset collected with another config.
    ``checksums``: also compare every file's content hash (reads every byte once).
    """
    data_dir = Path(data_dir)
    manifest = read_manifest(data_dir)
    if env_configs is not None:
        check_env_configs(data_dir, manifest, env_configs)
    wanted = set(scenarios) if scenarios is not None else None
    names = sorted(
        (n for n, r in manifest["shards"].items()
         if r["split"] == split and (wanted is None or r["scenario"] in wanted)),
        key=lambda n: (SCENARIOS.index(manifest["shards"][n]["scenario"]), manifest["shards"][n]["seeds"][0]),
    )
    if not names:
        raise DatasetError(f"no complete '{split}' shards at {data_dir}"
                           f"{'' if wanted is None else f' for scenarios {sorted(wanted)}'}: collect them first "
                           f"(python -m rl_veteranad.data --data {data_dir} --split {split})")
    shards, kept = [], []
    layout = None
    for name in names:
        record = manifest["shards"][name]
        try:
            marker = verify_shard(data_dir / SHARDS / name, record, checksums)
        except DatasetError as error:
            raise DatasetError(f"dataset at {data_dir}: {error}; rerun the collection with the same arguments to "
                               f"redo it") from error
        if layout is None:
            layout = marker["keys"]
        elif marker["keys"] != layout:
            raise DatasetError(f"dataset at {data_dir}: shard {name} stores {marker['keys']}, other shards {layout}")
        if record["frames"]:
            shards.append(TensorDict.load_memmap(data_dir / SHARDS / name))
            kept.append(name)
    return DemonstrationDataset(data_dir, split, manifest, kept, shards)
