#!/usr/bin/env bash
# Multi-node launch of any experiment on a SLURM GPU cluster, one process per node.
#
#   sbatch --nodes=4 launch/slurm.sbatch experiments.adapt \
#     --config experiments/configs/adapt.py:cosmos_14b --config.data.path=/data/latents \
#     --workdir /checkpoints/da14b
#
# jax.distributed.initialize() reads SLURM's environment (coordinator = first node), every
# process sees its node's GPUs, and the mesh spans all of them. Checkpoints must live on a
# filesystem shared by all nodes.
#SBATCH --job-name=d4m
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --exclusive
set -euo pipefail
module="$1"; shift
export XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_latency_hiding_scheduler=true"
export D4M_DISTRIBUTED=1
srun python -m "$module" "$@"
