"""What a dataset directory holds: the format version, the file and shard names, and the error for a bad one."""

from __future__ import annotations

from collections.abc import Sequence

FORMAT_VERSION = 3  # 2: the open-loop scoring fields (ego_state, agent_*, route_*); 3: the cameras' depth label
FORMAT_CHANGES = {2: "version 2 added the fields open-loop PDMS scoring needs (ego_state, agent_futures, agent_valid, "
                     "agent_size, agent_static, route_xy, route_speed_limit)",
                  3: "version 3 added the cameras' depth label (depth: metres along each optical axis, the "
                     "supervision of LSS's depth distribution)"}
MANIFEST = "manifest.json"
MARKER = "shard.json"
SHARDS = "shards"
TMP_SUFFIX = ".tmp"


class DatasetError(ValueError):
    """Missing, incomplete, corrupt or mismatched demonstrations; the message names the problem and the fix."""


def shard_name(split: str, scenario: str, seeds: Sequence[int]) -> str:
    return f"{split}-{scenario}-{seeds[0]:07d}-{seeds[-1]:07d}"
