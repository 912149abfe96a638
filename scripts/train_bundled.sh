#!/usr/bin/env bash
# Rebuilds assets/models/ from nothing: demos → frames → train-encoder → features → train →
# eval, then copies the results in and writes SHA256SUMS. Every stage keeps what it already
# wrote, so an interrupted run continues. On the 2-core reference VM the renders dominate
# (~110 ms per step for two cameras on lavapipe, ~39k steps for 500 PickCube demos).
# DATA (default data/bundled) holds the intermediate files, ~12 GB of renders.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
S="bash scripts/slotscope"
DATA="${DATA:-data/bundled}"
PICK_DEMOS="${PICK_DEMOS:-500}"
STATE_DEMOS="${STATE_DEMOS:-1000}"
STATE_EPOCHS="${STATE_EPOCHS:-60}"
ENC_DEMOS="${ENC_DEMOS:-40}"
ENC_EPOCHS="${ENC_EPOCHS:-2}"
POLICY_EPOCHS="${POLICY_EPOCHS:-3}"
EVAL_EPISODES="${EVAL_EPISODES:-50}"
OUT=assets/models

# 1. Motion-planner demos (training seeds) and a few held-out ones for the binding report.
$S demos --env PickCube-v1 --count "$PICK_DEMOS" --seeds 0..9999 --out "$DATA/demos/PickCube-v1"
$S demos --env PickCube-v1 --count "$STATE_DEMOS" --seeds 0..9999 --out "$DATA/demos/state-PickCube-v1"
$S demos --env StackCube-v1 --count 16 --seeds 0..9999 --out "$DATA/demos/StackCube-v1"
$S demos --env PickCube-v1 --count 8 --seeds 10000..10100 --allow-eval-seeds --out "$DATA/demos/heldout-PickCube-v1"
$S demos --env StackCube-v1 --count 6 --seeds 10000..10100 --allow-eval-seeds --out "$DATA/demos/heldout-StackCube-v1"

# 2. Render every demo step once (two processes: lavapipe renders on one thread each).
$S frames --env StackCube-v1 --demos "$DATA/demos/StackCube-v1" --out "$DATA/frames/StackCube-v1"
$S frames --demos "$DATA/demos/PickCube-v1" --limit "$PICK_DEMOS" --shard 0/2 --out "$DATA/frames/PickCube-v1" &
$S frames --demos "$DATA/demos/PickCube-v1" --limit "$PICK_DEMOS" --shard 1/2 --out "$DATA/frames/PickCube-v1"
wait
$S frames --demos "$DATA/demos/heldout-PickCube-v1" --out "$DATA/frames/heldout-PickCube-v1"
$S frames --env StackCube-v1 --demos "$DATA/demos/heldout-StackCube-v1" --out "$DATA/frames/heldout-StackCube-v1"

# 3. The encoder (privileged mask supervision; see assets/models/README.md).
RAYON_NUM_THREADS=1 $S train-encoder \
  --frames "$DATA/frames/PickCube-v1" --frames "$DATA/frames/StackCube-v1" --max-demos "$ENC_DEMOS" --stride 2 \
  --epochs "$ENC_EPOCHS" --heldout "$DATA/frames/heldout-PickCube-v1" --heldout "$DATA/frames/heldout-StackCube-v1" \
  --heldout-stride 2 --out "$OUT/spot-small"

# 3b. spot-small-pos: the encoder fine-tuned with the position term (the cube's and the goal's
#     slot regress their world position; the state tokens of the same demos give it), on the
#     renders of demos 0-199 — not the pixel policy's encoder, the study's
#     (docs/study/demos-probe-slots-pos.toml).
$S features --demos "$DATA/demos/PickCube-v1" --limit 200 --encoder state --out "$DATA/features/state-enc"
$S train-encoder --frames "$DATA/frames/PickCube-v1" --positions "$DATA/features/state-enc" --max-demos 200 \
  --stride 2 --epochs 8 --init "$OUT/spot-small/encoder.safetensors" --lr 1e-3 --out "$OUT/spot-small-pos"
$S binding --frames "$DATA/frames/heldout-PickCube-v1" --stride 2 \
  --weights "$OUT/spot-small-pos/encoder.safetensors" --out "$OUT/spot-small-pos/binding.md"

# 4. Features from the cached renders, then behaviour cloning with the 2d-exact goal.
for i in 0 1; do
  RAYON_NUM_THREADS=1 $S features --frames "$DATA/frames/PickCube-v1" --shard "$i/2" --encoder spot-small \
    --weights "$OUT/spot-small/encoder.safetensors" --out "$DATA/features/spot-small" &
done
wait
$S features --frames "$DATA/frames/PickCube-v1" --encoder spot-small --weights "$OUT/spot-small/encoder.safetensors" \
  --out "$DATA/features/spot-small"   # the manifest over all shards
$S train --features "$DATA/features/spot-small" --goal 2d-exact --config small --epochs "$POLICY_EPOCHS" \
  --save-every 1 --batch-size 128 --lr 1e-3 --dropout 0 --init all --out "$DATA/runs/pickcube-small"

# 5. Held-out evaluation of the last checkpoint, then the copy into assets/models.
CKPT="$(ls -d "$DATA/runs/pickcube-small"/ckpt_* | sort | tail -1)"
$S eval --policy "$CKPT" --episodes "$EVAL_EPISODES" --max-steps 120 --workers 2 --out "$DATA/eval/pickcube-small"
P="$OUT/pickcube-policy"
rm -rf "$P" && mkdir -p "$P/ckpt" "$P/eval"
cp "$CKPT"/{model.safetensors,config.json,normalization.json} "$P/ckpt/"
cp "$DATA/runs/pickcube-small"/{seeds.json,loss.csv} "$P/"
cp "$DATA/eval/pickcube-small"/{report.md,report.json} "$P/eval/"
python3 - "$DATA/runs/pickcube-small/run.json" "$P/run.json" <<'PY'
import json, sys
run = json.load(open(sys.argv[1]))
run["encoder_weights"] = "../spot-small/encoder.safetensors"   # relative to this folder
run["features"] = "data/bundled/features/spot-small (scripts/train_bundled.sh)"
json.dump(run, open(sys.argv[2], "w"), indent=2)
PY

# 6. The state-token control (nothing rendered): features from the demos' env states, the
#    small policy, the full protocol (sweep on 10000-10199, 3 x 300 on 10200-11099).
$S features --demos "$DATA/demos/state-PickCube-v1" --encoder state --out "$DATA/features/state"
$S train --features "$DATA/features/state" --goal none --config small --epochs "$STATE_EPOCHS" \
  --save-every 10 --batch-size 256 --lr 1e-3 --init all --out "$DATA/runs/pickcube-state"
$S eval --sweep "$DATA/runs/pickcube-state" --workers 2 --out "$DATA/eval/pickcube-state"
BEST="$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["best_checkpoint"])' "$DATA/eval/pickcube-state/report.json")"
P="$OUT/pickcube-state-policy"
rm -rf "$P" && mkdir -p "$P/ckpt" "$P/eval"
cp "$BEST"/{model.safetensors,config.json,normalization.json} "$P/ckpt/"
cp "$DATA/runs/pickcube-state"/{seeds.json,loss.csv} "$P/"
cp "$DATA/eval/pickcube-state"/{report.md,report.json} "$P/eval/"
python3 - "$DATA/runs/pickcube-state/run.json" "$P/run.json" "$BEST" <<'PY'
import json, sys
run = json.load(open(sys.argv[1]))
run["features"] = "data/bundled/features/state (scripts/train_bundled.sh)"
run["checkpoint"] = sys.argv[3].rsplit("/", 1)[-1]
json.dump(run, open(sys.argv[2], "w"), indent=2)
PY
(cd "$OUT" && sha256sum spot-small/encoder.safetensors spot-small/train.json \
  spot-small-pos/encoder.safetensors spot-small-pos/train.json pickcube-policy/run.json \
  pickcube-policy/seeds.json pickcube-policy/ckpt/model.safetensors pickcube-policy/ckpt/config.json \
  pickcube-policy/ckpt/normalization.json pickcube-state-policy/run.json pickcube-state-policy/seeds.json \
  pickcube-state-policy/ckpt/model.safetensors pickcube-state-policy/ckpt/config.json \
  pickcube-state-policy/ckpt/normalization.json > SHA256SUMS)
du -sh "$OUT"
