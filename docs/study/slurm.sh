#!/usr/bin/env bash
# A study on a Slurm cluster: one array task per shard of the plan's arms, then one report job
# that waits for all of them. Every task runs from the same checkout on a shared file system.
#   bash docs/study/slurm.sh docs/study/representation.toml runs/study/representation 5
# (N = the number of arms runs one arm per task). A task that dies is simply resubmitted:
# the study resumes what its arm had finished.
set -euo pipefail
PLAN="$1"; OUT="$2"; N="${3:-1}"
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
# The jobs run in $ROOT: paths given from here are made absolute, and $OUT made before sbatch
# opens the logs in it (Slurm does not create a missing --output folder).
PLAN="$(cd "$(dirname "$PLAN")" && pwd)/$(basename "$PLAN")"
mkdir -p "$OUT"; OUT="$(cd "$OUT" && pwd)"
jid=$(sbatch --parsable --job-name=slotscope-study --array="0-$((N - 1))" --cpus-per-task=2 \
  --output="$OUT/slurm-%A_%a.log" --chdir="$ROOT" \
  --wrap="scripts/slotscope study '$PLAN' --out '$OUT' --shard \$SLURM_ARRAY_TASK_ID/$N")
sbatch --parsable --job-name=slotscope-report --dependency="afterok:$jid" --output="$OUT/slurm-report.log" \
  --chdir="$ROOT" --wrap="scripts/slotscope study '$PLAN' --out '$OUT' --report"
echo "submitted array job $jid ($N tasks) and its report job"
