#!/usr/bin/env bash
# Session 9's third device call: the grasp shake at larger batches (each of the 24 real YCB grasps
# repeated 128x: 3,072 grasps per launch) against MuJoCo C on the host's cores, then the default
# `jaxeval` run on the GPU, cold and then warm (persistent compile cache), its tables kept.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
log grasp x128
python3 jaxeval/bench/device_runs/export_ycb.py /tmp/ycb
timeout ${T_G:-200} python3 -m jaxeval.bench grasp --models /tmp/ycb --repeat 128 --out $O/grasp_x128.json 2>&1 | grep -v "import warp\|import mujoco_warp"
log default run cold
( time timeout ${T_R:-200} python3 -c "from jaxeval.app import main; main()" hydra.run.dir=$O/run progress=false ) > $O/default_cold.log 2>&1
tail -4 $O/default_cold.log
log default run warm
( time timeout ${T_R2:-120} python3 -c "from jaxeval.app import main; main()" hydra.run.dir=$O/run2 progress=false resume=false ) > $O/default_warm.log 2>&1
tail -4 $O/default_warm.log
rm -rf $O/run/figures $O/run2/figures $O/run/shards $O/run2/shards
log done
