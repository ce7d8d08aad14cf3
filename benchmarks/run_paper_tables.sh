#!/usr/bin/env bash
# Every evaluation behind the paper's tables and ablation figures, then one report:
#   Table I / II  (success rate / state error; rows = methods, columns = collect, split, redistribute)
#                 -> results/table-{mpc,heuristic,random}-<task>   (workbench eval, recipes/eval.toml)
#   Fig. n_view   -> results/views-{1,2,3,4}-<task>               (recipes/ablation-views-*.toml)
#   Fig. n_particles -> results/particles-{25,50,100}-<task>       (recipes/ablation-particles-*.toml)
#   Fig. mp       -> results/mp-steps-{1,2,3}-<task>               (recipes/ablation-mp-steps-*.toml;
#                    steps 1 and 2 are trained first from data/default-model/gs, 3 = the shipped model)
#   generalisation table -> results/shape-{cube,sphere,capsule}-<task> (recipes/generalisation-*.toml)
#   report        -> results/report/report.md, views.png, particles.png, mp_steps.png
#
# Every eval runs with --resume: re-running the script continues where it stopped and skips what
# is done. Knobs (environment variables):
#   TRIALS=20            trials per (method, task, setting); the paper uses 100 in simulation
#   WORKERS=2            parallel trials per eval (one torch thread each)
#   OUT=results          where result directories go
#   TASKS="collect split redistribute"
#   SECTIONS="tables views particles mp shapes"   (add "finisher" for the rows without the end-game physics
#                        finisher, on by default for one-region targets since schema 5 (plan.finish_stray = 0: the
#                        paper's planner), and with its costlier variants, recipes/eval-finisher.toml and
#                        eval-finisher-cheap.toml: finish_stray = 8, ~2x / ~1.4x the time per trial; add "budget"
#                        for the MPC rows at EXTEND_PUSHES pushes, `workbench extend`: only their failures re-run)
#   CHECKPOINT=          checkpoint of the method rows ('' = the shipped model)
#   EXTRA=               extra workbench arguments for every eval, e.g. "--set episode.max_pushes=5"
#   EXTEND_PUSHES=30     the push budget of the "budget" section's rows (QUICK: 5)
#   QUICK=1              a small version: TRIALS=2, tasks collect and split, cheap planning/fitting
# Example of the small version:  QUICK=1 OUT=results/quick benchmarks/run_paper_tables.sh
set -euo pipefail
cd "$(dirname "$0")/.."
WB=${WB:-workbench}
command -v "$WB" >/dev/null || WB=.venv/bin/workbench

QUICK=${QUICK:-0}
if [ "$QUICK" = 1 ]; then
  TRIALS=${TRIALS:-2}
  TASKS=${TASKS:-"collect split"}
  EXTEND_PUSHES=${EXTEND_PUSHES:-5}
  EXTRA=${EXTRA:-"--set episode.max_pushes=3 --set plan.num_samples=8 --set plan.num_iters=8 --set splat.iters_cold=60 --set splat.iters_warm=20"}
fi
TRIALS=${TRIALS:-20}
WORKERS=${WORKERS:-2}
OUT=${OUT:-results}
TASKS=${TASKS:-"collect split redistribute"}
SECTIONS=${SECTIONS:-"tables views particles mp shapes"}
CHECKPOINT=${CHECKPOINT:-}
EXTEND_PUSHES=${EXTEND_PUSHES:-30}
EXTRA=${EXTRA:-}
# shellcheck disable=SC2206
EXTRA_ARGS=($EXTRA)
CKPT_ARGS=()
[ -n "$CHECKPOINT" ] && CKPT_ARGS=(--checkpoint "$CHECKPOINT")

has() { [[ " $SECTIONS " == *" $1 "* ]]; }
ev() {  # ev OUT_NAME TASK ARGS...
  local name=$1 task=$2; shift 2
  echo "== $name"
  "$WB" eval --task "$task" --trials "$TRIALS" --workers "$WORKERS" --resume --out "$OUT/$name" "$@" "${EXTRA_ARGS[@]}"
}

start=$(date +%s)
for task in $TASKS; do
  if has tables; then
    ev "table-mpc-$task" "$task" --recipe recipes/eval.toml --policy mpc "${CKPT_ARGS[@]}" --set 'eval.label="GS-MPC (ours)"'
    ev "table-heuristic-$task" "$task" --recipe recipes/eval.toml --policy heuristic
    ev "table-random-$task" "$task" --recipe recipes/eval.toml --policy random
  fi
  if has finisher; then  # not in the default SECTIONS: the end-game physics finisher's variants, and the planner without it
    ev "table-mpc-nofinisher-$task" "$task" --recipe recipes/eval.toml --policy mpc "${CKPT_ARGS[@]}" \
      --set plan.finish_stray=0 --set 'eval.label="GS-MPC without the finisher (the paper planner)"'
    ev "table-mpc-finisher-$task" "$task" --recipe recipes/eval-finisher.toml "${CKPT_ARGS[@]}"
    ev "table-mpc-finisher-cheap-$task" "$task" --recipe recipes/eval-finisher-cheap.toml "${CKPT_ARGS[@]}"
  fi
  if has budget; then
    echo "== table-mpc-$task-push$EXTEND_PUSHES"
    "$WB" extend "$OUT/table-mpc-$task" --max-pushes "$EXTEND_PUSHES" --workers "$WORKERS" \
      --out "$OUT/table-mpc-$task-push$EXTEND_PUSHES"
  fi
  if has views; then
    for v in 1 2 3 4; do ev "views-$v-$task" "$task" --recipe "recipes/ablation-views-$v.toml" "${CKPT_ARGS[@]}"; done
  fi
  if has particles; then
    for v in 25 50 100; do ev "particles-$v-$task" "$task" --recipe "recipes/ablation-particles-$v.toml" "${CKPT_ARGS[@]}"; done
  fi
  if has mp; then
    for v in 1 2; do
      if [ ! -f "runs/mp-steps-$v/checkpoints/last.safetensors" ]; then
        if [ ! -d data/default-model/gs ]; then
          echo "mp ablation: data/default-model/gs is missing; build it with recipes/default-model.toml (collect, splat) first" >&2
          exit 2
        fi
        "$WB" train data/default-model/gs --recipe "recipes/ablation-mp-steps-$v.toml"
      fi
      ev "mp-steps-$v-$task" "$task" --recipe "recipes/ablation-mp-steps-$v.toml"
    done
    ev "mp-steps-3-$task" "$task" --recipe recipes/ablation-mp-steps-3.toml "${CKPT_ARGS[@]}"
  fi
  if has shapes; then
    for s in cube sphere capsule; do ev "shape-$s-$task" "$task" --recipe "recipes/generalisation-$s.toml" "${CKPT_ARGS[@]}"; done
  fi
done

"$WB" report "$OUT" --out "$OUT/report"
echo "all evaluations done in $(( $(date +%s) - start )) s; see $OUT/report/report.md"
