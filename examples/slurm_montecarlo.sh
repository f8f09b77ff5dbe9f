#!/bin/bash
# A Monte Carlo run over several nodes: one process per node, every process given the
# same arguments (same seed), results gathered to process 0, which writes --out.
# docs/cluster.md explains what runs where and how to resume.
#
#   sbatch examples/slurm_montecarlo.sh                 # a new run
#   RESUME=--resume sbatch examples/slurm_montecarlo.sh # continue it after a cut
#
#SBATCH --job-name=dsude-mc
#SBATCH --nodes=4
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=32
#SBATCH --time=01:00:00
#SBATCH --output=dsude-mc-%j.log
#SBATCH --signal=INT@120

set -euo pipefail

# A folder every node sees (a shared file system): process 0 writes the chunks and
# results there; on --resume every process reads which chunks are done.
OUT=${OUT:-$HOME/runs/mc_1M}
N=${N:-1000000}
SEED=${SEED:-0}

# The repository, installed into a virtual environment on the shared file system:
#   python3 -m venv .venv && . .venv/bin/activate && pip install -e .
cd "${SLURM_SUBMIT_DIR}"
. .venv/bin/activate

# Process 0's node is the coordinator; any free port on it.
COORD=$(scontrol show hostnames "${SLURM_JOB_NODELIST}" | head -n 1):${PORT:-29517}

# srun starts one task per node and forwards Ctrl-C / the --signal above (SIGINT)
# to all of them: each finishes the chunk in progress, process 0 writes what is done.
srun --kill-on-bad-exit=1 python tuning/montecarlo.py \
    --n "${N}" --seed "${SEED}" --chunk 65536 \
    --out "${OUT}" ${RESUME:-} --no-progress \
    --distributed --coordinator "${COORD}" \
    --num-processes "${SLURM_NTASKS}" --process-id "${SLURM_PROCID}"
