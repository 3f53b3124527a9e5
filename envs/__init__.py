"""Closed-loop driving on highway-env: trajectory actions, PDM scoring, labels.

Importing the package registers the ``veteranad/*-v0`` scenarios with gymnasium.
"""

from envs import scenarios as _scenarios  # noqa: F401  (registration side effect)
