#!/usr/bin/env bash
# Single-host launch of an experiment on all local accelerators.
#
#   launch/local.sh experiments.adapt --config experiments/configs/adapt.py:cosmos_2b \
#     --config.data.kind=shards --config.data.path=/data/latents --workdir runs/da2b
set -euo pipefail
module="$1"; shift
exec python -m "$module" "$@"
