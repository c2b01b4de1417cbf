#!/usr/bin/env bash
# Session 25 (~8 min; carry .whl, .gpu_d1; no machine came in session 25, so none of it has run yet), on every
# fourth object (45) unless named "all":
#   q4_unsorted    the graph in input order (JAXEVAL_WALK_SORT=0: sessions 19-24's layout)
#   q4_default     the graph's slots along a Morton curve of the target (nn_walk.SORT, the default now)
#   q4_lists       sorted lists with scan bounds (JAXEVAL_WALK_LISTS=1, nn_walk.Lists), next entry prefetched
#   q4_lists_plain the same, one entry after the other (JAXEVAL_WALK_PREFETCH=0)
#   q4_lists_sums  lists with the sums in the walk kernel (JAXEVAL_WALK_SUMS=1, staged in session 24)
# then the default and the fastest lists arm over all 177 (winners against brute64). Every arm's answers are
# exact (tests); only time moves. Next, on the same warm machine: run_s25b.sh with the fastest arm's variables
# (printed last) for a profile and Nsight Compute.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
arm q4_unsorted 0:177:4 JAXEVAL_WALK_SORT=0
arm q4_default 0:177:4
arm q4_lists 0:177:4 JAXEVAL_WALK_LISTS=1
arm q4_lists_plain 0:177:4 JAXEVAL_WALK_LISTS=1 JAXEVAL_WALK_PREFETCH=0
arm q4_lists_sums 0:177:4 JAXEVAL_WALK_LISTS=1 JAXEVAL_WALK_SUMS=1
BEST=$(python3 -c "
import json
t = {}
for name in ('q4_lists', 'q4_lists_plain', 'q4_lists_sums'):
    try:
        t[name] = list(json.load(open('$O/d1_' + name + '.json'))['times'].values())[0][0]
    except Exception:
        pass
print(min(t, key=t.get) if t else 'q4_lists')")
case $BEST in
  q4_lists_plain) BEST_ENV="JAXEVAL_WALK_LISTS=1 JAXEVAL_WALK_PREFETCH=0" ;;
  q4_lists_sums) BEST_ENV="JAXEVAL_WALK_LISTS=1 JAXEVAL_WALK_SUMS=1" ;;
  *) BEST_ENV="JAXEVAL_WALK_LISTS=1" ;;
esac
echo "fastest lists arm: $BEST ($BEST_ENV)"
T_ARM=150 arm all_default 0:177
T_ARM=150 arm all_lists 0:177 $BEST_ENV
q4_logs
rm -f $O/d1_all_default.log $O/d1_all_lists.log
# (at most 8 files come back: d1_q4_{unsorted,default,lists,lists_plain,lists_sums}.json, d1_all_default.json,
# d1_all_lists.json, q4_logs.txt)
log "done; next: bash jaxeval/bench/device_runs/run_s25b.sh $BEST_ENV"
