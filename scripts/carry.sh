#!/usr/bin/env bash
# Carries one study arm's training state from a machine that is going away to the next one,
# through the checkout (the only thing that outlives a replaced VM here):
#   bash scripts/carry.sh save    runs/study/representation-pos dense-pos
#   bash scripts/carry.sh restore runs/study/representation-pos dense-pos
# `save` copies the arm's run folder — its ckpt_* and newest snapshot_* (weights, AdamW moments,
# trainer.json: kilobytes to a few MB for the `small` policy), loss curve and seeds — its
# stage seconds and the study's plan.toml (which a `trained_in` plan checks) into
# assets/carry/<study>/<arm>/; `restore` puts them back where the study
# looks, never over a run that is already there. Demos, frames and features are not carried:
# they are made again from their seeds, and `train --resume` refuses to continue on features
# whose normalisation differs from the run's. An evaluation under way travels too: its finished
# episodes (episodes.jsonl, its workers' and earlier runs' as well), their trajectories and
# settings, so `eval` resumes there and runs only the rest — but not its failures.rrd (camera
# frames: MBs an episode); `slotscope replay EVAL/…/episodes.h5 --label L` rebuilds a carried
# failure's recording from its trajectory. Save after the study has stopped (a SIGTERM to it
# saves a snapshot where training was; an HDF5 file open for writing can tear, and its episodes
# then run again); remove the carried folder once the arm is scored.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
usage() { echo "usage: bash scripts/carry.sh save|restore STUDY_OUT ARM  (e.g. runs/study/representation-pos dense-pos)" >&2; exit 2; }
[ $# -eq 3 ] || usage
what="$1"; out="${2%/}"; arm="$3"
arm_dir="$out/arms/$arm"
carry="${SLOTSCOPE_CARRY:-$ROOT/assets/carry}/$(basename "$out")/$arm"
case "$what" in
  save)
    [ -d "$arm_dir/run" ] || { echo "carry: $arm_dir/run does not exist: nothing to save (is the study folder right?)" >&2; exit 1; }
    mkdir -p "$(dirname "$carry")"
    tmp="$(mktemp -d "$(dirname "$carry")/.$arm.XXXXXX")"
    trap 'rm -rf "$tmp"' EXIT
    mkdir -p "$tmp/run" "$tmp/logs"
    # The run's own files, every finished checkpoint, and only the newest snapshot.
    # (not the lock file or a killed save's `.NAME.partial-PID`)
    find "$arm_dir/run" -maxdepth 1 -type f ! -name '.*' -exec cp -p {} "$tmp/run/" \;
    for d in "$arm_dir"/run/ckpt_*/; do [ -f "$d/trainer.json" ] && cp -rp "$d" "$tmp/run/"; done
    snap="$(ls -d "$arm_dir"/run/snapshot_*/ 2>/dev/null | sort | tail -1 || true)"
    [ -n "$snap" ] && [ -f "$snap/trainer.json" ] && cp -rp "$snap" "$tmp/run/"
    [ -f "$arm_dir/logs/seconds.json" ] && cp -p "$arm_dir/logs/seconds.json" "$tmp/logs/"
    [ -f "$out/plan.toml" ] && cp -p "$out/plan.toml" "$tmp/plan.toml"
    # (an evaluation stopped before its first episode leaves nothing worth carrying)
    finished="$( (find "$arm_dir/eval" -name episodes.jsonl -exec cat {} + 2>/dev/null || true) | grep -c . || true)"
    if [ "$finished" -gt 0 ]; then
      mkdir -p "$tmp/eval"
      (cd "$arm_dir/eval" && find . -type f ! -name '*.rrd' ! -name '.*' -exec cp -p --parents {} "$tmp/eval/" \;)
      echo "carry: $arm_dir/eval: $finished finished episode line(s) across its episodes.jsonl files (a worker's repeat in the merged one once its phase ends) and their trajectories carried; its failures.rrd is not (replay rebuilds a failure's recording from episodes.h5)"
    fi
    rm -rf "$carry"; mv "$tmp" "$carry"; trap - EXIT
    echo "carry: saved $arm_dir → $carry ($(du -sh "$carry" | cut -f1))"
    ;;
  restore)
    [ -d "$carry/run" ] || { echo "carry: nothing carried at $carry" >&2; exit 1; }
    if [ -e "$arm_dir/run" ]; then
      echo "carry: $arm_dir/run already exists: left as it is (remove it to take the carried state)" >&2
      exit 1
    fi
    mkdir -p "$arm_dir/logs"
    cp -rp "$carry/run" "$arm_dir/run"
    if [ -d "$carry/eval" ]; then
      if [ -e "$arm_dir/eval" ]; then
        echo "carry: kept $arm_dir/eval (an evaluation ran here before the restore): the carried episodes are not added" >&2
      else
        cp -rp "$carry/eval" "$arm_dir/eval"
      fi
    fi
    if [ -f "$carry/logs/seconds.json" ]; then
      if [ -e "$arm_dir/logs/seconds.json" ]; then
        echo "carry: kept $arm_dir/logs/seconds.json (the study ran here before the restore): the carried stage seconds are not added" >&2
      else
        cp -p "$carry/logs/seconds.json" "$arm_dir/logs/"
      fi
    fi
    # The study's own record of its plan, so that a plan scoring this run (`trained_in`) can
    # check it before the study itself runs here; one already there is the study's, kept.
    if [ -f "$carry/plan.toml" ] && [ ! -e "$out/plan.toml" ]; then
      cp -p "$carry/plan.toml" "$out/plan.toml"
    fi
    echo "carry: restored $carry → $arm_dir (the study resumes it: scripts/slotscope study PLAN --arm $arm)"
    ;;
  *) usage ;;
esac
