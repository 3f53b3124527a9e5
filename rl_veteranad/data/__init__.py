"""Expert demonstrations: parallel collection into memory-mapped TensorDict shards, and zero-copy reading.

    python -m rl_veteranad.data --split both          # the data section of configs/pretrain.yaml
    python -m rl_veteranad.data --train-seeds 2 --val-seeds 1 --scenarios merge duration=6

**Collection.** The expert (PDM-Closed by default, any built-in policy by name)
drives the first ``seeds_per_scenario`` seeds of a split of every scenario.
Episodes are grouped into shards of ``shard_size`` seeds; each shard is one task
of a worker pool (one thread per worker, ``OMP_NUM_THREADS=1``), run in-process
when ``workers == 1``.  A worker keeps a shard's frames in memory (about 135 KB a
frame with the tiny rig) and writes them once.

**A frame** is the state at one plan step of an episode: the observation, the labels, the future the
expert drove (the imitation target), its plan, and what open-loop scoring needs; ``envs.recording`` records
it and lists every field.  A frame is kept only if the episode ran 8 more complete plan steps after it.

**Storage** (``layout.FORMAT_VERSION``)::

    <data_dir>/manifest.json          index of the complete shards + the configs they were collected with
    <data_dir>/shards/<name>/         TensorDict(...).memmap(): meta.json + one <key>.memmap per tensor
    <data_dir>/shards/<name>/shard.json   completion marker: seeds, frames, per-episode outcome, file sizes, checksums

``<name>`` is ``<split>-<scenario>-<first seed>-<last seed>``.  A worker writes
its shard into ``<name>.tmp/``, writes the marker last, then renames the
directory to ``<name>`` (atomic); the main process then records it in the
manifest (atomic replace).  So an interruption (Ctrl-C, kill) leaves at worst a
``.tmp`` directory or a complete-but-unrecorded shard: on resume, ``.tmp``
directories are removed, a complete shard that the manifest misses is verified
and adopted, a recorded shard that fails verification (missing or cut file,
frame count that disagrees with the manifest, missing marker) is deleted and
redone, and only the seeds no complete shard holds are collected.  Reading
(``load_dataset``) verifies every shard the same way before opening it and
refuses a bad one (tensordict itself would silently load a cut memmap file,
zero-filling it, and skip a missing one).

**Config identity.** The manifest holds each scenario's resolved env config
(the camera rig's YAML inlined, display-only keys dropped), its hash
(``env_config_hash``), the rig's hash and the expert.  A run whose config differs
for any scenario, whose rig differs, or that asks for a scenario the dataset was
not created with is refused with the differing keys named: datasets are never
mixed.

**Reading** is zero-copy: ``DemonstrationDataset`` holds the shards' memmapped
TensorDicts; ``ds[i]`` is a TensorDict of memmap views (do not write into it),
``ds.get_batch(indices)`` gathers a batch (the only copy), and ``__getitems__``
lets ``torch.utils.data.DataLoader(ds, batch_size=..., collate_fn=lambda b: b)``
fetch whole batches at once.

The package, one job a module: ``layout`` (format version, file names, ``DatasetError``), ``identity``
(resolved env configs, their hashes and differences, ``check_env_configs``), ``manifest`` (read / write and the
collection lock), ``shards`` (write / verify / load), ``collection`` (shard tasks, the worker pool, resuming,
``collect``), ``dataset`` (``DemonstrationDataset``, ``load_dataset``) and ``__main__`` (the command line).
"""

from rl_veteranad.data.collection import collect, collect_from_config
from rl_veteranad.data.dataset import DemonstrationDataset, load_dataset
from rl_veteranad.data.layout import DatasetError

__all__ = ["DatasetError", "DemonstrationDataset", "collect", "collect_from_config", "load_dataset"]
