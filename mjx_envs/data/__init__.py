"""Demonstration datasets of `mjx_envs` tasks: LIBERO-layout HDF5 files and batched collection.

  from mjx_envs.data import collect_task, libero_hdf5

`libero_hdf5` holds the on-disk format (one file per task, `docs/dataset_format.md`) and its
atomic writer; `collection` runs a policy with the evaluation protocol and appends the kept
episodes. Needs h5py (imported when a file is read or written).
"""

from mjx_envs.data import libero_hdf5
from mjx_envs.data.collection import TaskSummary, collect_task, episode_from_rollout, record_step
from mjx_envs.data.libero_hdf5 import DatasetFileError, Episode, demo_file_path

__all__ = [
  "DatasetFileError",
  "Episode",
  "TaskSummary",
  "collect_task",
  "demo_file_path",
  "episode_from_rollout",
  "libero_hdf5",
  "record_step",
]
