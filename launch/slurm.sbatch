#!/usr/bin/env bash
# Multi-node SLURM launch of an experiment, one process per GPU.
#
#   sbatch --nodes=4 launch/slurm.sbatch python -m experiments.adapt \
#     --config experiments/configs/presets_scale.py:cosmos_14b_32gpu \
#     --config.data.path=/data/latents --workdir /checkpoints/da14b
#
# srun starts (nodes x 8) tasks. In each, d4m_jax.distributed.initialize() (experiments/
# runtime.setup) reads SLURM_NTASKS / SLURM_PROCID, and JAX's SLURM detection picks the
# coordinator (first node of the step, port JAX_COORDINATOR_PORT or one derived from the job
# id) and the task's GPU (local device SLURM_LOCALID). Every task must therefore see all GPUs of
# its node: no --gpus-per-task / CUDA_VISIBLE_DEVICES narrowing (--gpu-bind=none below).
# The mesh spans every GPU of the job; checkpoints (--workdir) must be on a filesystem shared
# by all nodes, and the data path readable from every node.
#
# Variables (optional, exported before sbatch or edited here):
#   JAX_COORDINATOR_PORT  coordinator port on the first node (default: from SLURM_JOB_ID)
#   D4M_XLA_FLAGS         extra XLA flags appended to the defaults below
#   NCCL_DEBUG            e.g. WARN / INFO when debugging the interconnect
#SBATCH --job-name=d4m
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=12
#SBATCH --exclusive
#SBATCH --output=%x-%j.out
set -euo pipefail
if [[ $# -lt 1 ]]; then
  echo "usage: sbatch --nodes=N launch/slurm.sbatch CMD [ARGS...]" >&2
  exit 2
fi
# Overlap the FSDP all-gathers / reduce-scatters with compute.
export XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_latency_hiding_scheduler=true ${D4M_XLA_FLAGS:-}"
# A missing process layout is an error, not a silent single-GPU run.
export D4M_DISTRIBUTED=1
# Each task preallocates this share of its own GPU (JAX's default is 0.75).
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.9}"
echo "d4m: $SLURM_JOB_NUM_NODES nodes x $SLURM_NTASKS_PER_NODE tasks; nodes $SLURM_JOB_NODELIST"
srun --kill-on-bad-exit=1 --gpu-bind=none "$@"
